//! Content-addressed checkpoint files: `DIR/<sha256>.safetensors`, written
//! atomically (a temporary file, fsync, rename, fsync of the directory),
//! so a reader never sees half a checkpoint and a crash leaves none.

use std::io::Write;
use std::path::{Path, PathBuf};

use sha2::{Digest, Sha256};

use crate::{Error, Result};

/// The hex sha256 of `bytes`.
pub fn sha256_hex(bytes: &[u8]) -> String {
    hex(&Sha256::digest(bytes))
}

fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

/// Where checkpoints live.
pub struct Blobs {
    dir: PathBuf,
}

/// The size of the reserve file: room, once it is removed, to record why
/// a job failed when the disk is full.
pub const RESERVE: usize = 1 << 20;

impl Blobs {
    /// Opens (creating) the directory, and its reserve file when there is
    /// room for one.
    pub fn open(dir: &Path) -> Result<Blobs> {
        std::fs::create_dir_all(dir)
            .map_err(|e| Error::Other(format!("{}: cannot create: {e}", dir.display())))?;
        let blobs = Blobs {
            dir: dir.to_path_buf(),
        };
        let reserve = blobs.reserve();
        if !reserve.exists() {
            let tmp = dir.join(".reserve.tmp");
            let made = std::fs::File::create(&tmp).and_then(|mut f| {
                f.write_all(&vec![0u8; RESERVE])?;
                f.sync_all()
            });
            match made {
                Ok(()) => std::fs::rename(&tmp, &reserve)
                    .map_err(|e| Error::Other(format!("{}: {e}", reserve.display())))?,
                // A full disk already: it runs without one.
                Err(e) if crate::is_full(&e) => {
                    let _ = std::fs::remove_file(&tmp);
                }
                Err(e) => {
                    return Err(Error::Other(format!("{}: {e}", tmp.display())));
                }
            }
        }
        Ok(blobs)
    }

    fn reserve(&self) -> PathBuf {
        self.dir.join(".reserve")
    }

    /// Removes the reserve file, freeing its room; returns whether there
    /// was one.
    pub fn release_reserve(&self) -> bool {
        std::fs::remove_file(self.reserve()).is_ok()
    }

    /// The file of a checkpoint by its hash (which must be 64 hex digits:
    /// nothing else can name a path).
    pub fn path(&self, sha256: &str) -> Result<PathBuf> {
        if sha256.len() != 64 || !sha256.bytes().all(|b| b.is_ascii_hexdigit()) {
            return Err(Error::Invalid(format!("{sha256:?} is not a sha256")));
        }
        Ok(self
            .dir
            .join(format!("{}.safetensors", sha256.to_ascii_lowercase())))
    }

    /// Stores `bytes`; returns their sha256. Storing the same bytes twice
    /// keeps one file.
    pub fn put(&self, bytes: &[u8]) -> Result<String> {
        let sha = sha256_hex(bytes);
        let path = self.path(&sha)?;
        if path.exists() {
            return Ok(sha);
        }
        let tmp = self
            .dir
            .join(format!(".{sha}.{}.tmp", rand::random::<u32>()));
        let written = std::fs::File::create(&tmp).and_then(|mut f| {
            f.write_all(bytes)?;
            f.sync_all()
        });
        if let Err(e) = written.and_then(|()| std::fs::rename(&tmp, &path)) {
            // What was written of it goes, so a full disk gets its room back.
            let _ = std::fs::remove_file(&tmp);
            let msg = format!("{}: {e}", path.display());
            return Err(if crate::is_full(&e) {
                Error::Full(format!(
                    "the data directory is full: a {}-byte checkpoint could not be stored ({msg})",
                    bytes.len()
                ))
            } else {
                Error::Other(msg)
            });
        }
        if let Ok(d) = std::fs::File::open(&self.dir) {
            let _ = d.sync_all();
        }
        Ok(sha)
    }

    /// Reads a stored checkpoint and checks its hash.
    pub fn get(&self, sha256: &str) -> Result<Vec<u8>> {
        let path = self.path(sha256)?;
        let bytes = std::fs::read(&path)
            .map_err(|e| Error::NotFound(format!("checkpoint {sha256}: {e}")))?;
        if sha256_hex(&bytes) != sha256.to_ascii_lowercase() {
            return Err(Error::Other(format!(
                "{}: the file does not match its hash (corrupted on disk)",
                path.display()
            )));
        }
        Ok(bytes)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_hash_is_sha256() {
        // FIPS 180-2's "abc" test vector.
        assert_eq!(
            sha256_hex(b"abc"),
            "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad"
        );
    }

    #[test]
    fn blobs_round_trip_and_refuse_paths_and_corruption() {
        let temp = tempfile::tempdir().unwrap();
        let dir = temp.path().join("checkpoints");
        let blobs = Blobs::open(&dir).unwrap();
        let sha = blobs.put(b"weights").unwrap();
        assert_eq!(blobs.put(b"weights").unwrap(), sha);
        assert_eq!(blobs.get(&sha).unwrap(), b"weights");
        assert!(matches!(
            blobs.path("../../etc/passwd"),
            Err(Error::Invalid(_))
        ));
        std::fs::write(blobs.path(&sha).unwrap(), b"tampered").unwrap();
        assert!(matches!(blobs.get(&sha), Err(Error::Other(_))));
        // No temporary file is left behind: the checkpoint and the
        // reserve, which gives up its room when asked.
        let mut names: Vec<_> = std::fs::read_dir(&dir)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        names.sort();
        assert_eq!(
            names,
            [".reserve".to_string(), format!("{sha}.safetensors")]
        );
        assert_eq!(
            std::fs::metadata(dir.join(".reserve")).unwrap().len(),
            RESERVE as u64
        );
        assert!(blobs.release_reserve());
        assert!(!blobs.release_reserve());
    }
}
