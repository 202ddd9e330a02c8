//! The cryptography of signed requests (ring's Ed25519 and SHA-256): identity keys and their
//! files, signing a request and checking one, sealing a reply and checking a seal. The bytes
//! signed are fowm-proto's ([`fowm_proto::signing`]).

use fowm_proto::signing::{hex, parse_hex_bytes, reply_message, request_message};
use fowm_proto::{Caller, Error, ErrorCode, Identity, PublicKey, ReplySeal, Signature};
use ring::signature::{Ed25519KeyPair, KeyPair, UnparsedPublicKey, ED25519};
use std::path::Path;
use std::sync::Arc;

/// The first word of a secret identity key file (then 64 hex digits: the Ed25519 seed).
pub const SECRET_FILE_TAG: &str = "fowm-ed25519-secret";

/// The first word of a public key file (then 64 hex digits).
pub const PUBLIC_FILE_TAG: &str = "fowm-ed25519-public";

/// An Ed25519 identity key: signs a client's requests or a server's replies. Cheap to clone;
/// its Debug never shows the secret.
#[derive(Clone)]
pub struct SigningKey {
    pair: Arc<Ed25519KeyPair>,
    seed: [u8; 32],
    public: PublicKey,
}

impl std::fmt::Debug for SigningKey {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "SigningKey(public {})", self.public)
    }
}

impl SigningKey {
    /// A new key from the operating system's generator.
    pub fn generate() -> Self {
        let mut seed = [0u8; 32];
        getrandom(&mut seed);
        Self::from_seed(seed)
    }

    /// The key of a 32-byte Ed25519 seed (what PyNaCl calls the private key).
    pub fn from_seed(seed: [u8; 32]) -> Self {
        let pair = Ed25519KeyPair::from_seed_unchecked(&seed).expect("any 32 bytes are a seed");
        let public = PublicKey(pair.public_key().as_ref().try_into().expect("32 bytes"));
        Self { pair: Arc::new(pair), seed, public }
    }

    pub fn public(&self) -> PublicKey {
        self.public
    }

    pub fn sign(&self, message: &[u8]) -> Signature {
        Signature(self.pair.sign(message).as_ref().try_into().expect("64 bytes"))
    }

    /// The attachment of a request to `key_expr` with `body`, numbered `request`, signed.
    pub fn sign_request(
        &self,
        key_expr: &str,
        timeout_ms: u64,
        request: u64,
        body: &[u8],
    ) -> Caller {
        let message = request_message(key_expr, timeout_ms, request, &sha256(body));
        Caller::signed(self.public, self.sign(&message), timeout_ms, request)
    }

    /// The seal of a reply (`ok`, or an error's encoded bytes) to the request signed `request`.
    pub fn seal(&self, request: &Signature, ok: bool, body: &[u8]) -> ReplySeal {
        ReplySeal {
            server: self.public,
            signature: self.sign(&reply_message(request, ok, &sha256(body))),
        }
    }

    /// Writes the key to `path` (created with mode 0600, atomically; an existing file is kept
    /// and an error), and its public key beside it as `path.pub`.
    pub fn write_new(&self, path: &Path) -> Result<(), String> {
        if path.exists() {
            return Err(format!("{} exists: not overwriting an identity key", path.display()));
        }
        let secret = format!("{SECRET_FILE_TAG} {}\n", hex(&self.seed));
        write_private(path, secret.as_bytes())?;
        let public_path = public_path_of(path);
        std::fs::write(&public_path, format!("{PUBLIC_FILE_TAG} {}\n", self.public))
            .map_err(|e| format!("cannot write {}: {e}", public_path.display()))
    }

    /// The key in `path` (a file [`SigningKey::write_new`] wrote), for `what` (e.g. "the
    /// server's identity key"); the error names the file, never its content.
    pub fn read(path: &Path, what: &str) -> Result<Self, String> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| format!("cannot read {what} file {}: {e}", path.display()))?;
        match tagged_hex::<32>(&text, SECRET_FILE_TAG) {
            Some(seed) => Ok(Self::from_seed(seed)),
            None if text.trim_start().starts_with(PUBLIC_FILE_TAG) => Err(format!(
                "{what} file {} holds a public key: give the secret key file (without .pub)",
                path.display()
            )),
            None => Err(format!(
                "{what} file {} is not \"{SECRET_FILE_TAG} <64 hex digits>\" (make one with \
                 `fowm-server keygen`)",
                path.display()
            )),
        }
    }

    /// The key in `path` if it exists, else a new one written there ([`SigningKey::write_new`]):
    /// a server's identity, kept across restarts as an SSH host key is.
    pub fn read_or_create(path: &Path, what: &str) -> Result<Self, String> {
        if path.exists() {
            return Self::read(path, what);
        }
        let key = Self::generate();
        key.write_new(path)?;
        Ok(key)
    }
}

/// The public key in `path`: a `.pub` file [`SigningKey::write_new`] wrote.
pub fn read_public_key_file(path: &Path, what: &str) -> Result<PublicKey, String> {
    let text = std::fs::read_to_string(path)
        .map_err(|e| format!("cannot read {what} file {}: {e}", path.display()))?;
    tagged_hex::<32>(&text, PUBLIC_FILE_TAG).map(PublicKey).ok_or_else(|| {
        format!("{what} file {} is not \"{PUBLIC_FILE_TAG} <64 hex digits>\"", path.display())
    })
}

/// The identity a service trusts for a role (an admin, a learner), from the key file `path`: a
/// public key file (or the secret key file beside it) for a signing holder, else the 32 hex
/// digits of a secret key that holder's requests carry.
pub fn read_trusted_identity(path: &Path, what: &str) -> Result<Identity, String> {
    match key_file_kind(path, what)? {
        KeyFile::Public => read_public_key_file(path, what).map(Identity::Signer),
        KeyFile::Secret => SigningKey::read(path, what).map(|key| Identity::Signer(key.public())),
        KeyFile::Bearer => crate::read_key_file(path, what).map(Identity::Key),
    }
}

/// `client` acting as the holder of the key file `path` (for `what`, e.g. "the admin key"):
/// signing with its secret key, or carrying its 32-hex-digit secret key.
pub fn acting_as(client: crate::Client, path: &Path, what: &str) -> Result<crate::Client, String> {
    match key_file_kind(path, what)? {
        KeyFile::Secret => Ok(client.with_signing_key(SigningKey::read(path, what)?)),
        KeyFile::Public => Err(format!(
            "{what} file {} holds a public key: a client takes the secret key file (without .pub)",
            path.display()
        )),
        KeyFile::Bearer => Ok(client.with_key(crate::read_key_file(path, what)?)),
    }
}

/// What a key file holds.
enum KeyFile {
    Public,
    Secret,
    Bearer,
}

fn key_file_kind(path: &Path, what: &str) -> Result<KeyFile, String> {
    let text = std::fs::read_to_string(path)
        .map_err(|e| format!("cannot read {what} file {}: {e}", path.display()))?;
    let text = text.trim_start();
    Ok(if text.starts_with(PUBLIC_FILE_TAG) {
        KeyFile::Public
    } else if text.starts_with(SECRET_FILE_TAG) {
        KeyFile::Secret
    } else {
        KeyFile::Bearer
    })
}

/// Where [`SigningKey::write_new`] puts the public key of the key file `path`.
pub fn public_path_of(path: &Path) -> std::path::PathBuf {
    let mut name = path.as_os_str().to_owned();
    name.push(".pub");
    name.into()
}

/// Whether `signature` is `public`'s signature of `message`.
pub fn verifies(public: &PublicKey, message: &[u8], signature: &Signature) -> bool {
    UnparsedPublicKey::new(&ED25519, &public.0).verify(message, &signature.0).is_ok()
}

/// Who sent a request with `caller` to `key_expr` carrying `body`: its secret key, or its public
/// key once its signature verifies. A request with both, neither, or a bad signature is refused.
pub fn identity_of(caller: &Caller, key_expr: &str, body: &[u8]) -> Result<Identity, Error> {
    match (caller.key, caller.signer, caller.signature) {
        (Some(key), None, None) => Ok(Identity::Key(key)),
        (None, Some(signer), Some(signature)) => {
            if caller.request == 0 {
                return Err(Error::bad_request("a signed request must carry a request number"));
            }
            let message =
                request_message(key_expr, caller.timeout_ms, caller.request, &sha256(body));
            match verifies(&signer, &message, &signature) {
                true => Ok(Identity::Signer(signer)),
                false => Err(Error::new(
                    ErrorCode::BadRequest,
                    "the request's signature does not verify (altered, or signed for another key)",
                )),
            }
        }
        _ => Err(Error::bad_request(
            "the caller attachment carries either a key, or a signer and a signature",
        )),
    }
}

/// Whether `seal` is `expected`'s seal of a reply (`ok`, `body`) to the request signed `request`.
pub fn seal_verifies(
    seal: &ReplySeal,
    expected: &PublicKey,
    request: &Signature,
    ok: bool,
    body: &[u8],
) -> bool {
    seal.server == *expected
        && verifies(expected, &reply_message(request, ok, &sha256(body)), &seal.signature)
}

pub fn sha256(bytes: &[u8]) -> [u8; 32] {
    ring::digest::digest(&ring::digest::SHA256, bytes).as_ref().try_into().expect("32 bytes")
}

fn getrandom(bytes: &mut [u8]) {
    use ring::rand::SecureRandom;
    ring::rand::SystemRandom::new()
        .fill(bytes)
        .expect("the operating system's random generator works");
}

/// The N bytes after `tag` in `text` ("TAG HEX", whitespace around allowed).
fn tagged_hex<const N: usize>(text: &str, tag: &str) -> Option<[u8; N]> {
    let mut words = text.split_whitespace();
    match (words.next(), words.next(), words.next()) {
        (Some(first), Some(hex), None) if first == tag => parse_hex_bytes::<N>(hex, tag).ok(),
        _ => None,
    }
}

/// Writes `bytes` to `path` readable by its owner only, atomically (a temporary file renamed).
fn write_private(path: &Path, bytes: &[u8]) -> Result<(), String> {
    use std::io::Write;
    let dir = path.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
    let fail = |e: std::io::Error| format!("cannot write {}: {e}", path.display());
    let mut file = tempfile::NamedTempFile::new_in(dir).map_err(fail)?;
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        file.as_file().set_permissions(std::fs::Permissions::from_mode(0o600)).map_err(fail)?;
    }
    file.write_all(bytes).map_err(fail)?;
    file.as_file().sync_all().map_err(fail)?;
    file.persist_noclobber(path).map_err(|e| fail(e.error))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_signed_request_verifies_and_any_change_to_it_does_not() {
        let key = SigningKey::generate();
        let caller = key.sign_request("ns/srv/a/env/x/step", 500, 7, b"body");
        let identity = identity_of(&caller, "ns/srv/a/env/x/step", b"body").unwrap();
        assert!(identity.matches(&Identity::Signer(key.public())));
        let refused = |caller: &Caller, key_expr: &str, body: &[u8]| {
            identity_of(caller, key_expr, body).unwrap_err().message
        };
        assert!(refused(&caller, "ns/srv/a/env/y/step", b"body").contains("does not verify"));
        assert!(refused(&caller, "ns/srv/a/env/x/step", b"bodY").contains("does not verify"));
        for changed in [Caller { request: 8, ..caller }, Caller { timeout_ms: 501, ..caller }] {
            assert!(refused(&changed, "ns/srv/a/env/x/step", b"body").contains("does not verify"));
        }
        let other = SigningKey::generate();
        let stolen = Caller { signer: Some(other.public()), ..caller };
        assert!(refused(&stolen, "ns/srv/a/env/x/step", b"body").contains("does not verify"));
        let both = Caller { key: Some(fowm_proto::ClientKey::random()), ..caller };
        assert!(refused(&both, "ns/srv/a/env/x/step", b"body").contains("either a key"));
        let unnumbered = key.sign_request("k", 1, 0, b"");
        assert!(refused(&unnumbered, "k", b"").contains("request number"));
    }

    /// The same figures as tests/python/test_signing.py's (PyNaCl): the two sides sign the same
    /// bytes.
    #[test]
    fn signatures_match_the_python_clients_byte_for_byte() {
        let key = SigningKey::from_seed([7; 32]);
        assert_eq!(
            key.public().to_string(),
            "ea4a6c63e29c520abef5507b132ec5f9954776aebebe7b92421eea691446d22c"
        );
        let caller = key.sign_request("fowm/srv/a/env/x/step", 1000, 42, b"body");
        let signature = caller.signature.unwrap();
        assert_eq!(
            hex(&signature.0),
            "3a48616550ce3627fb860c740f48f4c8527381c962d0c00daa8ce8541b515b7b\
             6b1a541b2b27897c1c42ab3369d4fbb7bcb3347ec0e725eedb75cc0795e6150c"
        );
        assert_eq!(
            hex(&key.seal(&signature, true, b"reply").signature.0),
            "773bdd13cdcf2fa1d84f13ca2dbb6f9ecfae9c05f3ca1e41750763433f176895\
             c2ef02bed935b4adbc1abc401b48a3c138b57335dfee9e2857327821dc1bd708"
        );
    }

    #[test]
    fn seals_verify_only_for_their_server_request_and_reply() {
        let (server, client) = (SigningKey::generate(), SigningKey::generate());
        let request = client.sign_request("k", 1, 1, b"").signature.unwrap();
        let seal = server.seal(&request, true, b"reply");
        assert!(seal_verifies(&seal, &server.public(), &request, true, b"reply"));
        assert!(!seal_verifies(&seal, &server.public(), &request, false, b"reply"));
        assert!(!seal_verifies(&seal, &server.public(), &request, true, b"replY"));
        assert!(!seal_verifies(&seal, &client.public(), &request, true, b"reply"));
        let other_request = client.sign_request("k", 1, 2, b"").signature.unwrap();
        assert!(!seal_verifies(&seal, &server.public(), &other_request, true, b"reply"));
    }

    #[test]
    fn key_files_round_trip_private_and_refuse_the_wrong_file() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("id.key");
        let key = SigningKey::read_or_create(&path, "the identity key").unwrap();
        #[cfg(unix)]
        {
            use std::os::unix::fs::PermissionsExt;
            let mode = std::fs::metadata(&path).unwrap().permissions().mode();
            assert_eq!(mode & 0o777, 0o600);
        }
        let again = SigningKey::read_or_create(&path, "the identity key").unwrap();
        assert_eq!(again.public(), key.public());
        let public = read_public_key_file(&public_path_of(&path), "the key").unwrap();
        assert_eq!(public, key.public());
        assert!(key.write_new(&path).unwrap_err().contains("exists"));
        let err = SigningKey::read(&public_path_of(&path), "the identity key").unwrap_err();
        assert!(err.contains("holds a public key"), "{err}");
        let secret = std::fs::read_to_string(&path).unwrap();
        std::fs::write(&path, "nonsense").unwrap();
        let err = SigningKey::read(&path, "the identity key").unwrap_err();
        assert!(err.contains("fowm-server keygen") && !err.contains("nonsense"), "{err}");
        assert!(!format!("{key:?}").contains(secret.split_whitespace().nth(1).unwrap()));
    }
}
