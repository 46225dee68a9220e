//! The one atomic write of a run directory.

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::Path;

use crate::RunsError;

/// Write `data` to `path` so that `path` holds either its old content or all
/// of `data`, also across a crash ([`write_atomic_with`]).
pub fn write_atomic(path: &Path, data: &[u8]) -> Result<(), RunsError> {
    write_atomic_with(path, |w| w.write_all(data))
}

/// Write `path` through `body` so that `path` holds either its old content
/// or all that `body` wrote, also across a crash: a temporary file next to
/// it, fsync, rename over `path`, fsync of the directory (which makes the
/// rename itself durable). On any error the temporary file is removed and
/// `path` is untouched. The temporary name starts with a dot and ends in
/// `.tmp` (`.NAME.tmp`), so no reader of the directory mistakes it for the
/// real file.
pub fn write_atomic_with(
    path: &Path,
    body: impl FnOnce(&mut dyn Write) -> std::io::Result<()>,
) -> Result<(), RunsError> {
    let name = path.file_name().ok_or_else(|| RunsError::file(path, "not a file path"))?;
    let dir = path.parent().filter(|d| !d.as_os_str().is_empty()).unwrap_or(Path::new("."));
    let tmp = dir.join(format!(".{}.tmp", name.to_string_lossy()));
    let written = File::create(&tmp).and_then(|mut f| {
        let mut w = BufWriter::new(&mut f);
        body(&mut w)?;
        w.flush()?;
        drop(w);
        f.sync_all()
    });
    if let Err(e) = written {
        // Named by the file asked for: the temporary one is an implementation detail.
        let _ = std::fs::remove_file(&tmp);
        return Err(RunsError::io(path, e));
    }
    if let Err(e) = std::fs::rename(&tmp, path) {
        let _ = std::fs::remove_file(&tmp);
        return Err(RunsError::io(path, e));
    }
    File::open(dir).and_then(|d| d.sync_all()).map_err(|e| RunsError::io(dir, e))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn replaces_whole_files_and_leaves_no_temporary() {
        let dir = std::env::temp_dir().join(format!("navthinker-atomic-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("dir");
        let p = dir.join("config.toml");
        write_atomic(&p, b"old").expect("write");
        write_atomic(&p, b"new content").expect("rewrite");
        assert_eq!(std::fs::read(&p).expect("read"), b"new content");
        let names: Vec<String> = std::fs::read_dir(&dir)
            .expect("list")
            .map(|e| e.expect("entry").file_name().to_string_lossy().into_owned())
            .collect();
        assert_eq!(names, vec!["config.toml".to_string()]);
        assert!(
            write_atomic(&dir.join("no/such/dir/f"), b"x").is_err(),
            "a missing directory is an error naming the file"
        );
        // A path taken by a directory: the rename fails, and the temporary file goes.
        std::fs::create_dir_all(dir.join("taken/x")).expect("dir");
        let e = write_atomic(&dir.join("taken"), b"data").expect_err("a directory is in the way");
        assert!(e.to_string().contains("taken"), "{e}");
        let mut names: Vec<String> = std::fs::read_dir(&dir)
            .expect("list")
            .map(|e| e.expect("entry").file_name().to_string_lossy().into_owned())
            .collect();
        names.sort();
        assert_eq!(names, vec!["config.toml".to_string(), "taken".to_string()]);
        let _ = std::fs::remove_dir_all(&dir);
    }
}
