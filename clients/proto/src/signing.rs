//! Signed requests, as data: Ed25519 public keys and signatures, the exact bytes a client signs
//! for a request and a server for its reply, and who a request comes from ([`Identity`]).
//!
//! A signed client sends its public key and the signature of [`request_message`] (the key
//! expression, its timeout, its request number and the SHA-256 of the body) instead of a secret
//! key; no secret crosses the wire, and a sniffed request can be neither altered nor replayed
//! (servers refuse a request number an env, or for `make` and `label` the identity, has seen
//! before). The server seals its reply with its own identity key over [`reply_message`], which
//! names the request's signature: a reply cannot be forged or moved to another request.
//! The cryptography itself (ring's Ed25519 and SHA-256) lives in fowm-client; docs/protocol.md
//! gives the same layouts byte by byte.

use crate::error::Error;
use crate::ids::ClientKey;
use serde::{Deserialize, Deserializer, Serialize, Serializer};
use std::fmt;
use std::str::FromStr;

/// Prefixes the signed bytes of a request: a signature made for anything else never verifies.
pub const REQUEST_TAG: &[u8] = b"fowm-request-1\0";

/// Prefixes the signed bytes of a reply.
pub const REPLY_TAG: &[u8] = b"fowm-reply-1\0";

/// How far a signed `make` or `label`'s request number (the client's clock in microseconds) may
/// be from the server's clock, in seconds: older ones are refused as replays.
pub const FRESHNESS_S: u64 = 300;

/// An Ed25519 public key: 32 bytes on the wire, 64 lowercase hex digits in files and logs.
#[derive(Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct PublicKey(pub [u8; 32]);

/// An Ed25519 signature (64 bytes on the wire).
#[derive(Clone, Copy, PartialEq, Eq)]
pub struct Signature(pub [u8; 64]);

/// `bytes` as lowercase hex digits, two a byte.
pub fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

/// Exactly `N` bytes from 2·N lowercase hex digits; the error names `what`.
pub fn parse_hex_bytes<const N: usize>(text: &str, what: &str) -> Result<[u8; N], Error> {
    let valid = text.len() == 2 * N && text.bytes().all(|b| matches!(b, b'0'..=b'9' | b'a'..=b'f'));
    if !valid {
        return Err(Error::bad_request(format!("{what} must be {} lowercase hex digits", 2 * N)));
    }
    let mut bytes = [0u8; N];
    for (i, byte) in bytes.iter_mut().enumerate() {
        *byte = u8::from_str_radix(&text[2 * i..2 * i + 2], 16).expect("two hex digits");
    }
    Ok(bytes)
}

impl fmt::Display for PublicKey {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&hex(&self.0))
    }
}

impl fmt::Debug for PublicKey {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "PublicKey({self})")
    }
}

impl FromStr for PublicKey {
    type Err = Error;
    fn from_str(text: &str) -> Result<Self, Error> {
        parse_hex_bytes(text, "an Ed25519 public key").map(Self)
    }
}

impl fmt::Debug for Signature {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "Signature({})", hex(&self.0[..8]))
    }
}

macro_rules! fixed_bytes_serde {
    ($type:ty, $n:literal, $what:literal) => {
        impl Serialize for $type {
            fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
                s.serialize_bytes(&self.0)
            }
        }

        impl<'de> Deserialize<'de> for $type {
            fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
                let bytes = serde_bytes::ByteBuf::deserialize(d)?;
                let array: [u8; $n] = bytes.as_slice().try_into().map_err(|_| {
                    serde::de::Error::custom(format!(
                        "{} must be {} bytes, got {}",
                        $what,
                        $n,
                        bytes.len()
                    ))
                })?;
                Ok(Self(array))
            }
        }
    };
}

fixed_bytes_serde!(PublicKey, 32, "an Ed25519 public key");
fixed_bytes_serde!(Signature, 64, "an Ed25519 signature");

/// Who a request comes from: the secret key it carries (an unsigned caller), or the public key
/// whose signature it carries. Envs belong to one identity; the two kinds never match each other.
#[derive(Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Identity {
    Key(ClientKey),
    Signer(PublicKey),
}

impl Identity {
    /// Whether `self` and `other` are one identity (secret keys compared in constant time).
    pub fn matches(&self, other: &Identity) -> bool {
        match (self, other) {
            (Identity::Key(a), Identity::Key(b)) => a.matches(b),
            (Identity::Signer(a), Identity::Signer(b)) => a == b,
            _ => false,
        }
    }

    /// Whether requests from it are signed.
    pub fn is_signed(&self) -> bool {
        matches!(self, Identity::Signer(_))
    }
}

impl fmt::Debug for Identity {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Identity::Key(key) => write!(f, "{key:?}"),
            Identity::Signer(public) => write!(f, "Signer({public})"),
        }
    }
}

/// The bytes a signed client signs for a request: [`REQUEST_TAG`], the key expression's length
/// (u32, little-endian) and bytes, `timeout_ms` and `request` (u64, little-endian each), then
/// the SHA-256 of the body.
pub fn request_message(
    key_expr: &str,
    timeout_ms: u64,
    request: u64,
    body_sha256: &[u8; 32],
) -> Vec<u8> {
    let mut message = Vec::with_capacity(REQUEST_TAG.len() + 4 + key_expr.len() + 16 + 32);
    message.extend_from_slice(REQUEST_TAG);
    message.extend_from_slice(&(key_expr.len() as u32).to_le_bytes());
    message.extend_from_slice(key_expr.as_bytes());
    message.extend_from_slice(&timeout_ms.to_le_bytes());
    message.extend_from_slice(&request.to_le_bytes());
    message.extend_from_slice(body_sha256);
    message
}

/// The bytes a server signs for its reply to the request signed `request_signature`:
/// [`REPLY_TAG`], the request's signature, 1 for a reply (0 for an error reply), then the
/// SHA-256 of the reply's body (the encoded [`crate::Error`] for an error).
pub fn reply_message(request_signature: &Signature, ok: bool, body_sha256: &[u8; 32]) -> Vec<u8> {
    let mut message = Vec::with_capacity(REPLY_TAG.len() + 64 + 1 + 32);
    message.extend_from_slice(REPLY_TAG);
    message.extend_from_slice(&request_signature.0);
    message.push(u8::from(ok));
    message.extend_from_slice(body_sha256);
    message
}

/// The seal on a server's reply to a signed request: its identity and signature of
/// [`reply_message`]. An `ok` reply carries it as its attachment; an error reply to a signed
/// request is a [`SealedError`].
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ReplySeal {
    pub server: PublicKey,
    pub signature: Signature,
}

/// An error reply to a signed request: the error, and the seal over its encoded bytes.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SealedError {
    #[serde(with = "serde_bytes")]
    pub error: Vec<u8>,
    pub seal: ReplySeal,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn public_keys_round_trip_as_hex_and_as_bytes() {
        let key = PublicKey([0xab; 32]);
        assert_eq!(key.to_string(), "ab".repeat(32));
        assert_eq!(key.to_string().parse::<PublicKey>().unwrap(), key);
        assert_eq!(crate::decode::<PublicKey>(&crate::encode(&key), "key").unwrap(), key);
        for bad in ["ab".repeat(31), "AB".repeat(32), "zz".repeat(32)] {
            assert!(bad.parse::<PublicKey>().unwrap_err().message.contains("64 lowercase hex"));
        }
        let short = crate::encode(&serde_bytes::ByteBuf::from(vec![1u8; 31]));
        let err = crate::decode::<PublicKey>(&short, "key").unwrap_err();
        assert!(err.message.contains("must be 32 bytes, got 31"), "{}", err.message);
    }

    #[test]
    fn identities_of_different_kinds_never_match() {
        let key = ClientKey::random();
        let signer = Identity::Signer(PublicKey([7; 32]));
        assert!(Identity::Key(key).matches(&Identity::Key(key)));
        assert!(signer.matches(&signer));
        assert!(!Identity::Key(key).matches(&signer));
        assert!(!signer.matches(&Identity::Signer(PublicKey([8; 32]))));
    }

    #[test]
    fn the_signed_bytes_bind_every_field() {
        let digest = [3u8; 32];
        let base = request_message("fowm/srv/a/env/x/step", 10, 5, &digest);
        assert!(base.starts_with(REQUEST_TAG));
        for other in [
            request_message("fowm/srv/a/env/y/step", 10, 5, &digest),
            request_message("fowm/srv/a/env/x/step", 11, 5, &digest),
            request_message("fowm/srv/a/env/x/step", 10, 6, &digest),
            request_message("fowm/srv/a/env/x/step", 10, 5, &[4u8; 32]),
        ] {
            assert_ne!(base, other);
        }
        let signature = Signature([9; 64]);
        assert_ne!(
            reply_message(&signature, true, &digest),
            reply_message(&signature, false, &digest)
        );
    }
}
