//! The known-servers file, as SSH's known_hosts: one `NAME HEX` per line (`#` starts a comment),
//! NAME `{namespace}/{server}` or `{namespace}/agent/{agent}`, HEX the identity's 64 hex digits.
//! A client given one ([`crate::Client::with_known_servers`], or `$FOWM_KNOWN_SERVERS` at open)
//! pins every name it holds and records there each identity it learns on first use.

use fowm_proto::PublicKey;
use std::collections::HashMap;
use std::path::Path;

/// The environment variable that names a known-servers file for every client a process opens.
pub const ENV_VAR: &str = "FOWM_KNOWN_SERVERS";

/// The identities `path` pins in `namespace`, by the client's server name (`agent/NAME` for an
/// agent service); a missing file pins none, and a bad line is an error naming the file and line.
pub fn read(path: &Path, namespace: &str) -> Result<HashMap<String, PublicKey>, String> {
    let text = match std::fs::read_to_string(path) {
        Ok(text) => text,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(HashMap::new()),
        Err(e) => {
            return Err(format!("cannot read the known-servers file {}: {e}", path.display()))
        }
    };
    let mut pins = HashMap::new();
    for (number, line) in text.lines().enumerate() {
        let words: Vec<&str> = line.split('#').next().unwrap_or("").split_whitespace().collect();
        let (name, hex) = match words.as_slice() {
            [] => continue,
            [name, hex] => (*name, *hex),
            _ => return Err(bad_line(path, number, line)),
        };
        let identity: PublicKey = hex.parse().map_err(|_| bad_line(path, number, line))?;
        let Some(rest) = name.strip_prefix(namespace).and_then(|r| r.strip_prefix('/')) else {
            continue;
        };
        let server = rest.strip_prefix("agent/").unwrap_or(rest);
        if !server.is_empty() && !server.contains('/') {
            pins.insert(rest.to_owned(), identity);
        }
    }
    Ok(pins)
}

fn bad_line(path: &Path, number: usize, line: &str) -> String {
    let shown: String = line.chars().take(80).collect();
    format!("{}:{}: expected NAME and 64 hex digits, got {shown:?}", path.display(), number + 1)
}

/// The file's name for the client's server name `server` (`agent/NAME` for an agent) in
/// `namespace`.
pub fn entry_name(namespace: &str, server: &str) -> String {
    format!("{namespace}/{server}")
}

/// Adds `NAME HEX` to `path` (made if missing), rewriting the file atomically, unless the file
/// names NAME already (another process recorded it meanwhile: the first identity recorded
/// stays); returns the identity the file pins NAME to. Processes that record at once take turns
/// (an exclusive lock on `{path}.lock`, which fowm's Python client takes too), so that none
/// loses another's entry.
pub fn record(path: &Path, name: &str, identity: &PublicKey) -> Result<PublicKey, String> {
    let lock_path = lock_path_of(path);
    let lock = std::fs::OpenOptions::new()
        .create(true)
        .truncate(false)
        .write(true)
        .open(&lock_path)
        .and_then(|file| file.lock().map(|()| file))
        .map_err(|e| format!("cannot lock {}: {e}", lock_path.display()))?;
    let mut text = match std::fs::read_to_string(path) {
        Ok(text) => text,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => String::new(),
        Err(e) => return Err(format!("cannot record in {}: {e}", path.display())),
    };
    // Another process may have recorded the name since this one read the file: the first
    // identity recorded stays, as first use means.
    let recorded = text.lines().find_map(|line| {
        let words: Vec<&str> = line.split('#').next().unwrap_or("").split_whitespace().collect();
        (words.len() == 2 && words[0] == name).then(|| words[1].to_owned())
    });
    if let Some(hex) = recorded {
        return hex
            .parse()
            .map_err(|_| format!("{}: {name}'s identity {hex:?} is not hex", path.display()));
    }
    if !text.is_empty() && !text.ends_with('\n') {
        text.push('\n');
    }
    text.push_str(&format!("{name} {identity}\n"));
    let written = fowm_common::write_atomically(path, text.as_bytes())
        .map_err(|e| format!("cannot record in {}: {e:#}", path.display()));
    drop(lock);
    written.map(|()| *identity)
}

/// The lock file beside the known-servers file `path`.
fn lock_path_of(path: &Path) -> std::path::PathBuf {
    let mut name = path.as_os_str().to_owned();
    name.push(".lock");
    name.into()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn entries_round_trip_per_namespace_and_bad_lines_are_named() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("known_servers");
        assert!(read(&path, "lab").unwrap().is_empty(), "a missing file pins none");
        let (a, b) = (PublicKey([1; 32]), PublicKey([2; 32]));
        record(&path, &entry_name("lab", "arm"), &a).unwrap();
        record(&path, &entry_name("lab", "agent/coach"), &b).unwrap();
        record(&path, &entry_name("lab/other", "arm"), &b).unwrap();
        let pins = read(&path, "lab").unwrap();
        assert_eq!(pins.len(), 2, "{pins:?}");
        assert_eq!((pins["arm"], pins["agent/coach"]), (a, b));
        assert_eq!(read(&path, "lab/other").unwrap()["arm"], b);
        std::fs::write(&path, "# a comment\nlab/arm not-hex\n").unwrap();
        let err = read(&path, "lab").unwrap_err();
        assert!(err.contains("known_servers:2: expected NAME and 64 hex digits"), "{err}");
    }

    #[test]
    fn concurrent_records_lose_no_entry() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("known_servers");
        std::thread::scope(|scope| {
            for i in 0..16u8 {
                let path = &path;
                scope.spawn(move || {
                    record(path, &entry_name("lab", &format!("arm{i}")), &PublicKey([i; 32]))
                        .unwrap();
                });
            }
        });
        let pins = read(&path, "lab").unwrap();
        assert_eq!(pins.len(), 16, "{pins:?}");
        // A name recorded meanwhile keeps its first identity.
        let kept = record(&path, &entry_name("lab", "arm3"), &PublicKey([9; 32])).unwrap();
        assert_eq!(kept, PublicKey([3; 32]), "the identity recorded first");
        assert_eq!(read(&path, "lab").unwrap()["arm3"], PublicKey([3; 32]));
    }
}
