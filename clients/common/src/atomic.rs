//! Crash-safe file replacement: a uniquely named temporary file in the same folder (`tempfile`),
//! flushed to disk, renamed over the target, and the folder synced, so a crash leaves either the
//! old file or the new one, and two writers of one path never share a temporary. Every file that
//! must survive a crash (manifests, chunks, checkpoints, run files) is written here.

use anyhow::Context;
use std::fs::File;
use std::io::Write;
use std::path::Path;
use tempfile::NamedTempFile;

/// Writes `bytes` to `path` atomically.
pub fn write_atomically(path: &Path, bytes: &[u8]) -> anyhow::Result<()> {
    write_atomically_with(path, |temporary| {
        let mut file = File::create(temporary)
            .with_context(|| format!("cannot create {}", temporary.display()))?;
        file.write_all(bytes).with_context(|| format!("cannot write {}", temporary.display()))
    })
}

/// Replaces `path` atomically with the file that `write` creates at the temporary path it is
/// given (for writers that take a path, such as libtorch's safetensors writer). The temporary is
/// removed if anything fails.
pub fn write_atomically_with(
    path: &Path,
    write: impl FnOnce(&Path) -> anyhow::Result<()>,
) -> anyhow::Result<()> {
    let dir = parent_dir(path);
    let temporary = temporary_in(dir, path)?;
    write(temporary.path())?;
    File::open(temporary.path())
        .and_then(|file| file.sync_all())
        .with_context(|| format!("cannot flush {}", temporary.path().display()))?;
    temporary.persist(path).with_context(|| format!("cannot replace {}", path.display()))?;
    File::open(dir)
        .and_then(|d| d.sync_all())
        .with_context(|| format!("cannot sync {}", dir.display()))
}

/// The folder holding `path` (`.` for a bare file name).
fn parent_dir(path: &Path) -> &Path {
    path.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."))
}

/// A new empty file `DIR/.NAME.XXXXXX.tmp` for `DIR/NAME`: in the same folder, so the rename stays
/// on one file system; deleted when dropped unless persisted.
fn temporary_in(dir: &Path, path: &Path) -> anyhow::Result<NamedTempFile> {
    let name =
        path.file_name().with_context(|| format!("{} is not a file path", path.display()))?;
    tempfile::Builder::new()
        .prefix(&format!(".{}.", name.to_string_lossy()))
        .suffix(".tmp")
        .tempfile_in(dir)
        .with_context(|| format!("cannot create a temporary file in {}", dir.display()))
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::fs;

    #[test]
    fn replaces_the_file_and_leaves_no_temporary() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("run.toml");
        write_atomically(&path, b"old").unwrap();
        write_atomically(&path, b"new").unwrap();
        assert_eq!(fs::read(&path).unwrap(), b"new");
        assert_eq!(fs::read_dir(dir.path()).unwrap().count(), 1, "no temporary is left");
    }

    #[test]
    fn a_failed_write_keeps_the_old_file() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("checkpoint.safetensors");
        write_atomically(&path, b"old").unwrap();
        let failed = write_atomically_with(&path, |temporary| {
            fs::write(temporary, b"half")?;
            anyhow::bail!("disk full")
        });
        assert!(failed.unwrap_err().to_string().contains("disk full"));
        assert_eq!(fs::read(&path).unwrap(), b"old");
        assert_eq!(fs::read_dir(dir.path()).unwrap().count(), 1, "the temporary is removed");
    }

    #[test]
    fn concurrent_writers_of_one_path_leave_one_whole_file() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("manifest.json");
        let contents: Vec<Vec<u8>> = (0..8u8).map(|i| vec![b'a' + i; 1 << 16]).collect();
        std::thread::scope(|scope| {
            for bytes in &contents {
                let path = &path;
                scope.spawn(move || {
                    for _ in 0..10 {
                        write_atomically(path, bytes).unwrap();
                    }
                });
            }
        });
        let written = fs::read(&path).unwrap();
        assert!(contents.contains(&written), "the file mixes writers' bytes");
        assert_eq!(fs::read_dir(dir.path()).unwrap().count(), 1, "no temporary is left");
    }
}
