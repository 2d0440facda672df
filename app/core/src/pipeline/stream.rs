//! Where a stack larger than memory lives: a band store on disk, or its
//! PNG frames read a band of rows at a time ([`rows::Streams`]), and the
//! free space the band store needs, checked before anything is decoded.

use std::path::{Path, PathBuf};

use wedgelight_processing::bands::{format_bytes, Layout};
use wedgelight_processing::rows::{self, Streams};
use wedgelight_processing::transfer::Decoding;

use crate::{Error, Setting};

/// The most scratch a band store may take by default: above it, PNG frames
/// are read straight from their files (24 MP x 256 at 16 bits would need
/// 36.9 GB). Other formats decode whole frames and take the store.
pub const DEFAULT_SCRATCH_LIMIT_BYTES: u64 = 4 << 30;

/// Lowers the free space the scratch check sees (bytes): for tests, which
/// cannot make a small filesystem without privileges.
pub const FREE_BYTES_ENV: &str = "WEDGELIGHT_SCRATCH_FREE_BYTES";

/// Bytes free for an unprivileged writer in `dir`'s filesystem, or `None`
/// where it cannot be told.
#[must_use]
pub fn free_bytes(dir: &Path) -> Option<u64> {
    let real = rustix::fs::statvfs(dir)
        .ok()
        .map(|s| s.f_bavail.saturating_mul(s.f_frsize));
    let knob = std::env::var(FREE_BYTES_ENV)
        .ok()
        .and_then(|v| v.trim().parse::<u64>().ok());
    match (real, knob) {
        (Some(r), Some(k)) => Some(r.min(k)),
        (r, k) => r.or(k),
    }
}

/// Refuses, in one sentence, a band store of `need_bytes` in `dir` that
/// its filesystem has no room for; `png` adds the way without a store.
pub fn check_room(dir: &Path, need_bytes: u64, png: bool) -> Result<(), Error> {
    let Some(free) = free_bytes(dir) else {
        return Ok(());
    };
    if need_bytes <= free {
        return Ok(());
    }
    let head = format!(
        "the scratch folder {} has {} free but the band store of this stack needs {}: point ",
        dir.display(),
        format_bytes(free),
        format_bytes(need_bytes),
    );
    Err(Error::new(if png {
        crate::sentence!(
            head,
            Setting::ScratchDir,
            " at a folder with room, or set ",
            Setting::ScratchLimit,
            " to 0 to read the frames without one",
        )
    } else {
        crate::sentence!(
            head,
            Setting::ScratchDir,
            " at a folder with room, or raise ",
            Setting::MemoryLimit,
            " to hold the stack in memory",
        )
    }))
}

/// The stack's home once [`wedgelight_processing::bands::plan`] chose
/// `layout`: `Some` streams when a band store over `scratch_limit_bytes`,
/// or over the scratch folder's free space, can be avoided (every frame a non-interlaced PNG); otherwise `None`
/// (in memory, or a band store, whose room is checked first).
pub fn choose(
    layout: Layout,
    paths: &[PathBuf],
    decoding: &Decoding,
    scratch_dir: &Path,
    scratch_limit_bytes: u64,
) -> Result<Option<Streams>, Error> {
    let Layout::Banded(plan) = layout else {
        return Ok(None);
    };
    let need = plan.total_bytes();
    let png = rows::streamable(paths, decoding.limits());
    // PNG frames need no store: stream them where the store is too large
    // for the limit or for the folder's free space.
    let no_room = free_bytes(scratch_dir).is_some_and(|free| need > free);
    if png && (need > scratch_limit_bytes || no_room) {
        return Ok(Some(Streams::new(paths, plan, decoding)?));
    }
    check_room(scratch_dir, need, png)?;
    Ok(None)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_store_larger_than_the_free_space_is_refused_in_one_sentence() {
        let dir = tempfile::tempdir().unwrap();
        let free = free_bytes(dir.path()).expect("statvfs of a temporary folder");
        assert!(check_room(dir.path(), 1, true).is_ok());
        let err = check_room(dir.path(), free.saturating_mul(2).max(1 << 40), true).unwrap_err();
        let e = err.to_string();
        assert!(e.contains("free") && e.contains("needs"), "{e}");
        // The advice names both ways out, as settings the front end spells.
        assert_eq!(
            err.settings(),
            vec![Setting::ScratchDir, Setting::ScratchLimit],
            "{e}"
        );
        assert_eq!(e.matches(". ").count(), 0, "one sentence: {e}");
    }
}
