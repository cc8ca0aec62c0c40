//! The reflectance field store (`common::store`) as the coordinator reads it
//! (relighting, the demo, resuming a capture): a manifest and the files it
//! names, from a disk that may hold anything. The input is a manifest and
//! files (see `dualphoto_fuzz::split_store`), written into a scratch directory
//! made once per process (under `$TMPDIR`), then opened through the public
//! API. Reading never panics; a level that reads is a well-formed CSC matrix.
//! The `.npy` files are also read with `common::io`'s readers.
#![no_main]

use common::config::RigConfig;
use common::store::{Store, MANIFEST};
use dualphoto_fuzz::split_store;
use libfuzzer_sys::fuzz_target;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

fn scratch() -> &'static Path {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        let dir = std::env::temp_dir().join(format!("dualphoto-fuzz-store-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).expect("a scratch directory for the store");
        dir
    })
}

fn read(dir: &Path) {
    let Ok(mut store) = Store::open(dir) else {
        return;
    };
    let (_, rig) = store.latest_capture();
    let _ = RigConfig::parse(rig, &dir.join(MANIFEST));
    let cameras = store.manifest.cameras.clone();
    for (i, c) in cameras.iter().enumerate() {
        let _ = store.read_flood(i);
        for l in &c.levels {
            if let Ok(m) = store.read_level(i, l) {
                assert_eq!(m.indptr.len(), m.blocks.len() + 1);
                assert_eq!(m.indptr.first(), Some(&0));
                assert_eq!(*m.indptr.last().unwrap(), m.pixels.len() as u64);
                assert!(m.indptr.windows(2).all(|w| w[0] < w[1]), "empty column");
                assert!(m.blocks.windows(2).all(|w| w[0] < w[1]), "blocks unsorted");
                assert_eq!(m.values.len(), m.pixels.len());
                let pixels = u64::from(c.width) * u64::from(c.height);
                assert!(m.pixels.iter().all(|&p| u64::from(p) < pixels));
                assert_eq!(m.nnz() as u64, l.nnz);
            }
            if l.checkpoint {
                let _ = store.read_checkpoint(i, l.level);
            }
        }
    }
    let _ = store.read_transport();
    // What resuming a capture does next (it rewrites the manifest).
    let _ = store.truncate_to_progress();
}

fn read_npy(path: &Path) {
    let _ = common::io::read_npy_f32(path);
    if let Ok(h) = common::io::read_npy_header(path) {
        if let [rows, cols, ..] = h.shape[..] {
            let _ =
                common::io::stream_dense_transport(path, rows, cols, 0.0, &mut |_row, _entries| {});
        }
    }
}

fuzz_target!(|data: &[u8]| {
    let dir = scratch();
    let (manifest, files) = split_store(data);
    if std::fs::write(dir.join(MANIFEST), manifest).is_err() {
        return;
    }
    let mut written = Vec::new();
    for (name, body) in &files {
        let path = dir.join(name);
        if let Some(parent) = path.parent() {
            if std::fs::create_dir_all(parent).is_err() {
                continue;
            }
        }
        if std::fs::write(&path, body).is_ok() {
            written.push(path);
        }
    }
    read(dir);
    for path in written
        .iter()
        .filter(|p| p.extension().is_some_and(|e| e == "npy"))
    {
        read_npy(path);
    }
    // The next input starts from an empty directory (subdirectories are kept:
    // they are few, and creating them again would cost every run).
    for path in &written {
        let _ = std::fs::remove_file(path);
    }
    let _ = std::fs::remove_file(dir.join(MANIFEST));
});
