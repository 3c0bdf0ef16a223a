//! Writing files so that a reader never sees half of one: through `NAME.tmp` and a rename (the
//! results file `gpcr submit` rewrites, fine-tuning's checkpoints and pictures).

use crate::error::{Error, Result};
use std::path::Path;

/// Let `write` fill `NAME.tmp` beside `path`, then rename it onto `path`.
pub fn replace_file(path: &Path, write: impl FnOnce(&Path) -> Result<()>) -> Result<()> {
    let name = path.file_name().map_or("file".into(), |n| n.to_string_lossy().into_owned());
    let tmp = path.with_file_name(format!("{name}.tmp"));
    write(&tmp)?;
    std::fs::rename(&tmp, path).map_err(|e| Error::io(path, &e))
}

/// [`replace_file`] with these bytes.
pub fn replace_file_bytes(path: &Path, bytes: &[u8]) -> Result<()> {
    replace_file(path, |tmp| std::fs::write(tmp, bytes).map_err(|e| Error::io(tmp, &e)))
}

#[cfg(test)]
mod tests {
    #[test]
    fn the_new_content_replaces_the_old_and_no_temporary_stays() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("state.json");
        super::replace_file_bytes(&p, b"old").unwrap();
        super::replace_file_bytes(&p, b"new").unwrap();
        assert_eq!(std::fs::read(&p).unwrap(), b"new");
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1);
    }
}
