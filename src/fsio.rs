//! The one way wrizz replaces a file: write a temp file in the same directory, fsync it, rename
//! it over the target, fsync the directory. A reader sees the old file or the new one, never a
//! half-written one, and a crash after the rename keeps the new one.
//!
//! Temp files are created with mode 0666 so that the process umask decides the final mode, as
//! for any other file a program creates (0644 under umask 022, 0664 under 002); tempfile's own
//! default, 0600, would make every plan and merged file private to its writer.

use anyhow::{Context, Result};
use std::io::Write;
use std::path::{Path, PathBuf};

/// Writes `bytes` to `path` atomically (see the module docs). Creates the directory if needed.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    write_atomic_parts(path, &[bytes])
}

/// As `write_atomic`, the file being `parts` one after another (no copy into one buffer).
pub fn write_atomic_parts<B: AsRef<[u8]>>(path: &Path, parts: &[B]) -> Result<()> {
    replace_with(path, |file, tmp_path| {
        let mut buffered = std::io::BufWriter::with_capacity(1 << 20, file);
        parts
            .iter()
            .try_for_each(|p| buffered.write_all(p.as_ref()))
            .and_then(|_| buffered.flush())
            .with_context(|| format!("writing {}", tmp_path.display()))
    })
}

/// For writers that want a path rather than bytes (tch's safetensors save, `image`'s save):
/// `write(tmp)` writes the whole file at `tmp`, a temp path in the target's directory whose
/// name ends in the target's extension (those writers choose the format from it); then the
/// temp file is fsynced and renamed over `path`.
pub fn write_atomic_with(path: &Path, write: impl FnOnce(&Path) -> Result<()>) -> Result<()> {
    replace_with(path, |_, tmp_path| write(tmp_path))
}

/// As `write_atomic_with`, for writers that record the file's own name inside it (libtorch's
/// TorchScript save names its archive after the file): `write` gets a path with the target's
/// file name, in a temp folder beside the target, and the file is then renamed over `path`.
pub fn write_atomic_named(path: &Path, write: impl FnOnce(&Path) -> Result<()>) -> Result<()> {
    refuse_special(path)?;
    let dir = parent_dir(path);
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    let name = path
        .file_name()
        .with_context(|| format!("{} names no file", path.display()))?;
    let tmp_dir = tempfile::Builder::new()
        .prefix(".wrizz-")
        .suffix(".tmp")
        .tempdir_in(&dir)
        .with_context(|| format!("creating a temp folder in {}", dir.display()))?;
    let tmp = tmp_dir.path().join(name);
    write(&tmp)?;
    std::fs::File::open(&tmp)
        .and_then(|f| f.sync_all())
        .with_context(|| format!("syncing {}", tmp.display()))?;
    std::fs::rename(&tmp, path).with_context(|| format!("replacing {}", path.display()))?;
    sync_dir(&dir);
    Ok(())
}

/// Makes a rename or create in `dir` durable. Best effort: some file systems refuse to fsync a
/// directory, and the data itself is already synced.
pub fn sync_dir(dir: &Path) {
    if let Ok(d) = std::fs::File::open(dir) {
        let _ = d.sync_all();
    }
}

/// Reads a whole file; the error names it.
pub fn read_named(path: &Path) -> Result<Vec<u8>> {
    if path.is_dir() {
        anyhow::bail!("{} is a folder, not a file", path.display());
    }
    std::fs::read(path).with_context(|| format!("cannot read {}", path.display()))
}

/// The folder a file at `path` lives in ("." for a bare file name).
pub fn parent_dir(path: &Path) -> PathBuf {
    match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
        _ => PathBuf::from("."),
    }
}

/// Refuses an output folder `dir` (given as `flag`) that exists as a file, or under a file, at
/// once: a command would otherwise do its slow work first and then fail creating the folder
/// with a raw OS error. `wanted` is what to give instead ("a new folder for the scenes"). A
/// folder, or a path not there yet, passes; what the folder may hold is each command's rule.
pub fn check_out_folder(dir: &Path, flag: &str, wanted: &str) -> Result<()> {
    // The nearest part of the path that exists decides: `plan.json/run` fails at plan.json.
    let Some((at, meta)) = dir
        .ancestors()
        .filter(|a| !a.as_os_str().is_empty())
        .find_map(|a| std::fs::metadata(a).ok().map(|m| (a, m)))
    else {
        return Ok(());
    };
    if meta.is_dir() {
        return Ok(());
    }
    let kind = if meta.is_file() {
        "a file"
    } else {
        special_kind(&meta.file_type())
    };
    anyhow::bail!(
        "{} is {kind}, not a folder; give {flag} {wanted}",
        at.display()
    )
}

/// An exclusive claim on a directory, held while the value lives and released by the kernel
/// when the process ends, however it ends (kill -9 and SSH drops included), so there is never
/// a stale lock to clear by hand.
#[derive(Debug)]
pub struct DirLock {
    _file: std::fs::File,
}

/// The lock file's name inside a locked directory.
pub const LOCK_FILE: &str = ".wrizz.lock";

/// Creates `dir` if needed and claims it for `what` (e.g. "wrizz train"), or fails at once
/// saying which process holds it. The file keeps the holder's pid for that message.
pub fn lock_dir(dir: &Path, what: &str) -> Result<DirLock> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let path = dir.join(LOCK_FILE);
    let mut file = std::fs::OpenOptions::new()
        .read(true)
        .write(true)
        .create(true)
        .truncate(false)
        .open(&path)
        .with_context(|| format!("creating {}", path.display()))?;
    match file.try_lock() {
        Ok(()) => {}
        Err(std::fs::TryLockError::WouldBlock) => {
            let written = std::fs::read_to_string(&path).unwrap_or_default();
            let holder = match written.trim() {
                "" => format!("another {what}"),
                text => text.to_string(),
            };
            anyhow::bail!(
                "{} is in use by {holder}; wait for it to finish, or choose another directory",
                dir.display()
            );
        }
        Err(std::fs::TryLockError::Error(e)) => {
            return Err(e).with_context(|| format!("locking {}", path.display()));
        }
    }
    // Only the holder writes, so the text is never mixed; best effort, the lock is what counts.
    let _ = file
        .set_len(0)
        .and_then(|_| writeln!(file, "{what} (process {})", std::process::id()));
    Ok(DirLock { _file: file })
}

// The shared steps: temp file (mode 0666 before the umask), `fill`, fsync, rename, fsync dir.
fn replace_with(path: &Path, fill: impl FnOnce(&std::fs::File, &Path) -> Result<()>) -> Result<()> {
    refuse_special(path)?;
    let dir = parent_dir(path);
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    let suffix = match path.extension() {
        Some(ext) => format!(".tmp.{}", ext.to_string_lossy()),
        None => ".tmp".to_string(),
    };
    let mut builder = tempfile::Builder::new();
    builder.prefix(".wrizz-").suffix(&suffix);
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        builder.permissions(std::fs::Permissions::from_mode(0o666));
    }
    let tmp = builder
        .tempfile_in(&dir)
        .with_context(|| format!("creating a temp file in {}", dir.display()))?;
    fill(tmp.as_file(), tmp.path())?;
    // Re-open by path: a writer given only the path may have replaced the file rather than
    // written into it, and this fsyncs whatever is there now.
    std::fs::File::open(tmp.path())
        .and_then(|f| f.sync_all())
        .with_context(|| format!("syncing {}", tmp.path().display()))?;
    tmp.persist(path)
        .map_err(|e| e.error)
        .with_context(|| format!("replacing {}", path.display()))?;
    sync_dir(&dir);
    Ok(())
}

/// An existing output that is not a regular file (a device such as /dev/null, a pipe, a folder)
/// is refused: the rename would replace it with a file.
fn refuse_special(path: &Path) -> Result<()> {
    let Ok(meta) = std::fs::metadata(path) else {
        return Ok(());
    };
    if meta.is_file() {
        return Ok(());
    }
    let kind = special_kind(&meta.file_type());
    anyhow::bail!(
        "{} is {kind}, not a regular file: wrizz writes an output by replacing the file, which \
         would replace it; give the path of a file (to discard the output, write it into a \
         temporary folder)",
        path.display()
    )
}

fn special_kind(t: &std::fs::FileType) -> &'static str {
    #[cfg(unix)]
    {
        use std::os::unix::fs::FileTypeExt;
        if t.is_char_device() {
            return "a character device";
        }
        if t.is_block_device() {
            return "a block device";
        }
        if t.is_fifo() {
            return "a named pipe";
        }
        if t.is_socket() {
            return "a socket";
        }
    }
    if t.is_dir() {
        "a folder"
    } else {
        "not a file"
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_output_that_is_a_device_pipe_or_folder_is_refused_and_left_alone() {
        let dir = tempfile::tempdir().unwrap();
        let fifo = dir.path().join("pipe");
        let made = std::process::Command::new("mkfifo")
            .arg(&fifo)
            .status()
            .unwrap();
        assert!(made.success());
        // /dev/null through a link: were the check to fail, the rename would replace the link,
        // never the device itself.
        let null = dir.path().join("null");
        std::os::unix::fs::symlink("/dev/null", &null).unwrap();
        for (target, kind) in [
            (null.as_path(), "a character device"),
            (fifo.as_path(), "a named pipe"),
            (dir.path(), "a folder"),
        ] {
            let e = write_atomic(target, b"x").unwrap_err().to_string();
            assert!(e.contains(kind) && e.contains("not a regular file"), "{e}");
        }
        use std::os::unix::fs::FileTypeExt;
        assert!(std::fs::metadata(&null)
            .unwrap()
            .file_type()
            .is_char_device());
        assert!(std::fs::metadata(&fifo).unwrap().file_type().is_fifo());
        // A regular file, or none, is written as before.
        let file = dir.path().join("out.json");
        write_atomic(&file, b"1").unwrap();
        write_atomic(&file, b"2").unwrap();
        assert_eq!(std::fs::read(&file).unwrap(), b"2");
    }

    #[test]
    fn an_output_folder_that_is_a_file_is_refused_naming_the_flag() {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("plan.json");
        std::fs::write(&file, "{}").unwrap();
        for path in [file.clone(), file.join("run")] {
            let e = check_out_folder(&path, "--out", "a folder for the run")
                .unwrap_err()
                .to_string();
            assert_eq!(
                e,
                format!(
                    "{} is a file, not a folder; give --out a folder for the run",
                    file.display()
                )
            );
        }
        // A folder, or a path not made yet (bare names included), is for the command to judge.
        check_out_folder(dir.path(), "-o", "x").unwrap();
        check_out_folder(&dir.path().join("new/run"), "-o", "x").unwrap();
        check_out_folder(Path::new("no-such-folder-here"), "-o", "x").unwrap();
    }

    #[test]
    fn a_locked_directory_refuses_a_second_claim_until_released() {
        let dir = tempfile::tempdir().unwrap();
        let run = dir.path().join("run");
        let first = lock_dir(&run, "wrizz train").unwrap();
        // flock conflicts between two opens even in one process, so this stands in for a
        // second process.
        let err = format!("{:#}", lock_dir(&run, "wrizz train").unwrap_err());
        assert!(err.contains("in use by wrizz train (process"), "{err}");
        assert!(err.contains(&std::process::id().to_string()), "{err}");
        drop(first);
        let again = lock_dir(&run, "wrizz bench-train").unwrap();
        let text = std::fs::read_to_string(run.join(LOCK_FILE)).unwrap();
        assert_eq!(
            text,
            format!("wrizz bench-train (process {})\n", std::process::id())
        );
        drop(again);
    }

    #[test]
    fn replaces_whole_files_and_leaves_no_temp_behind() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("sub/out.json");
        write_atomic(&path, b"one").unwrap();
        write_atomic_parts(&path, &[b"tw".as_slice(), b"o"]).unwrap();
        assert_eq!(std::fs::read(&path).unwrap(), b"two");
        let names: Vec<_> = std::fs::read_dir(dir.path().join("sub"))
            .unwrap()
            .map(|e| e.unwrap().file_name())
            .collect();
        assert_eq!(names, vec!["out.json"]);
    }

    #[test]
    fn path_writers_get_a_temp_path_with_the_target_extension() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("weights.safetensors");
        let mut seen = PathBuf::new();
        write_atomic_with(&path, |tmp| {
            seen = tmp.to_path_buf();
            // Like tch and image: create the file afresh at the path.
            std::fs::write(tmp, b"data")?;
            Ok(())
        })
        .unwrap();
        assert_eq!(seen.parent(), Some(dir.path()));
        assert_eq!(seen.extension().unwrap(), "safetensors");
        assert!(!seen.exists());
        assert_eq!(std::fs::read(&path).unwrap(), b"data");
    }

    #[test]
    fn a_failed_write_keeps_the_old_file() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("plan.json");
        write_atomic(&path, b"old").unwrap();
        let err = write_atomic_with(&path, |_| anyhow::bail!("encoder failed")).unwrap_err();
        assert!(format!("{err:#}").contains("encoder failed"));
        assert_eq!(std::fs::read(&path).unwrap(), b"old");
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1);
    }
}
