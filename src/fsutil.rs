//! Atomic file output, and a lock for files that several processes rewrite.
//!
//! Everything ccl writes goes to a temporary name beside the target and is renamed into place,
//! so a killed process never leaves a half-written file under the final name.

use crate::error::{IoContext, Result};
use std::fs::{self, File};
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

/// `path`'s hidden sibling `.<name>.<suffix>`, where work towards `path` is done.
pub fn hidden_sibling(path: &Path, suffix: &str) -> PathBuf {
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    path.with_file_name(format!(".{name}.{suffix}"))
}

fn temporary_name(path: &Path) -> PathBuf {
    hidden_sibling(path, &format!("tmp{}", std::process::id()))
}

/// The folder [`replace_dir_atomic`] fills before renaming it to `dir`. Its name does not
/// depend on the process, so what an interrupted call left is removed by the next one.
pub fn staging_dir(dir: &Path) -> PathBuf {
    hidden_sibling(dir, "partial")
}

/// A folder removed when this goes out of scope, whether the work in it succeeded or not.
pub struct RemovedOnDrop(pub PathBuf);

impl Drop for RemovedOnDrop {
    fn drop(&mut self) {
        let _ = fs::remove_dir_all(&self.0);
    }
}

/// Writes `path` atomically through a buffered writer handed to `fill`.
pub fn write_atomic_with(
    path: &Path,
    fill: impl FnOnce(&mut BufWriter<File>) -> std::io::Result<()>,
) -> Result<()> {
    if let Some(parent) = path.parent().filter(|p| !p.as_os_str().is_empty()) {
        fs::create_dir_all(parent).at(parent)?;
    }
    let tmp = temporary_name(path);
    let result = (|| {
        let mut w = BufWriter::new(File::create(&tmp)?);
        fill(&mut w)?;
        w.flush()?;
        w.into_inner().map_err(|e| e.into_error())?.sync_all()?;
        fs::rename(&tmp, path)
    })();
    if result.is_err() {
        let _ = fs::remove_file(&tmp);
    }
    result.at(path)
}

/// Writes `bytes` to `path` atomically.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    write_atomic_with(path, |w| w.write_all(bytes))
}

/// Replaces the directory `dir` by the one `fill` builds in its [`staging_dir`].
///
/// A failure inside `fill` leaves the previous `dir` (if any) untouched.
pub fn replace_dir_atomic(dir: &Path, fill: impl FnOnce(&Path) -> Result<()>) -> Result<()> {
    let tmp = staging_dir(dir);
    if tmp.exists() {
        fs::remove_dir_all(&tmp).at(&tmp)?;
    }
    fs::create_dir_all(&tmp).at(&tmp)?;
    if let Err(e) = fill(&tmp) {
        let _ = fs::remove_dir_all(&tmp);
        return Err(e);
    }
    if dir.exists() {
        fs::remove_dir_all(dir).at(dir)?;
    }
    fs::rename(&tmp, dir).at(dir)
}

/// `target` relative to the folder `base` (both absolute, or both relative to the same
/// folder), climbing with `..` where they part.
pub fn relative_path(target: &Path, base: &Path) -> PathBuf {
    let (t, b): (Vec<_>, Vec<_>) = (target.components().collect(), base.components().collect());
    let common = t.iter().zip(&b).take_while(|(x, y)| x == y).count();
    if common == 0 && target.is_absolute() {
        return target.to_path_buf();
    }
    let mut out = PathBuf::new();
    for _ in common..b.len() {
        out.push("..");
    }
    for c in &t[common..] {
        out.push(c);
    }
    if out.as_os_str().is_empty() {
        out.push(".");
    }
    out
}

/// An exclusive lock on a folder, held until dropped: processes that rewrite the same files
/// of one folder (the shards of an experiment writing its table) take turns. The lock is the
/// operating system's on `<dir>/.ccl-lock`, released when the process ends however it ends.
pub struct FolderLock {
    _file: File,
}

impl FolderLock {
    pub fn acquire(dir: &Path) -> Result<FolderLock> {
        fs::create_dir_all(dir).at(dir)?;
        let path = dir.join(".ccl-lock");
        let file = fs::OpenOptions::new()
            .create(true)
            .truncate(false)
            .write(true)
            .open(&path)
            .at(&path)?;
        file.lock().at(&path)?;
        Ok(FolderLock { _file: file })
    }
}

#[cfg(test)]
mod tests {
    use super::relative_path;
    use std::path::Path;

    #[test]
    fn relative_paths() {
        let r = |t: &str, b: &str| relative_path(Path::new(t), Path::new(b));
        assert_eq!(r("/data/demo/dcc", "/data/site"), Path::new("../demo/dcc"));
        assert_eq!(r("/data/site", "/data/site"), Path::new("."));
        assert_eq!(r("/data/site/a", "/data/site"), Path::new("a"));
    }
}
