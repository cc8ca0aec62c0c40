//! The reflectance field store on disk: per camera (or sub-view) and per level,
//! the sparse transport in CSC form as plain `.npy` files, and a JSON manifest
//! that is the truth about what is complete. The format is documented for
//! readers in other languages in `docs/store.md`.
//!
//! Durability: every array file is written and fsynced before the manifest that
//! names it, and the manifest is replaced atomically (temp file, fsync, rename,
//! fsync of the directory). A crash leaves either the old manifest or the new
//! one, never a manifest naming a file that is not whole. Every path is built
//! here from numbers; nothing a peer sends becomes a path. Reading checks every
//! file against the manifest and reports the file by name, never panics.

use crate::acquisition::Rgb;
use crate::geometry::{BlockGrid, ProjectorSize};
use crate::transport::{CameraTransport, LevelMatrix, Transport};
use crate::wire::CALIBRATION_LEVEL;
use serde::{Deserialize, Serialize};
use std::io::Write;
use std::path::{Component, Path, PathBuf};

pub const FORMAT: &str = "dual-photography-store";
pub const FORMAT_VERSION: u32 = 1;
pub const MANIFEST: &str = "manifest.json";

#[derive(Debug, thiserror::Error)]
#[error("{}: {message}", path.display())]
pub struct StoreError {
    pub path: PathBuf,
    pub message: String,
}

fn serr(path: &Path, message: impl Into<String>) -> StoreError {
    StoreError {
        path: path.to_path_buf(),
        message: message.into(),
    }
}

/// One camera's level for [`Store::write_levels`]: `level` is the capture's
/// level index or [`CALIBRATION_LEVEL`]; `checkpoint` the level summary and
/// the pipeline state to resume from; `flood` the camera's merged floodlit
/// image (the calibration level's).
#[derive(Clone, Copy)]
pub struct LevelWrite<'a> {
    pub camera: usize,
    pub level: u32,
    pub matrix: &'a LevelMatrix,
    pub checkpoint: Option<(&'a crate::acquisition::LevelSummary, &'a [u8])>,
    pub flood: Option<&'a [Rgb]>,
}

/// Levels encoded by [`Store::stage_levels`], to be written (on any thread)
/// and then recorded by [`Store::commit_levels`].
/// A store file to write: its key (path in the store) and bytes.
type File = (String, Vec<u8>);

pub struct StagedLevels {
    backend: Backend,
    files: Vec<File>,
    stored: Vec<(usize, StoredLevel, bool)>,
}

impl StagedLevels {
    /// Writes and fsyncs every file (each by temp file and rename).
    pub fn write(&self) -> Result<(), StoreError> {
        let files: Vec<(&str, &[u8])> = self
            .files
            .iter()
            .map(|(k, v)| (k.as_str(), v.as_slice()))
            .collect();
        self.backend.put_many(&files)
    }

    /// Bytes of the files.
    pub fn bytes(&self) -> usize {
        self.files.iter().map(|(_, b)| b.len()).sum()
    }
}

/// A copy of a store ([`Store::stager`]) that stages levels and, once
/// their files are durable, commits them, on a thread of its own. Its
/// manifest is the store's when the copy was made; the store, meanwhile,
/// writes no manifest of its own, and afterwards records the same levels
/// in memory ([`Store::note_levels`]).
pub struct Stager(Store);

impl Stager {
    /// As [`Store::stage_levels`].
    pub fn stage_levels(&self, writes: &[LevelWrite<'_>]) -> Result<StagedLevels, StoreError> {
        self.0.stage_levels(writes)
    }

    /// As [`Store::commit_levels`], with the capture's description as the
    /// store has it now (`capture`; `None`: as it was when copied);
    /// `complete`: the same manifest marks the capture complete (its last
    /// level), as [`Store::mark_complete`] would after it.
    pub fn commit_levels(
        &mut self,
        staged: &StagedLevels,
        progress: Option<LevelProgress>,
        capture: Option<CaptureInfo>,
        complete: bool,
    ) -> Result<(), StoreError> {
        if let Some(capture) = capture {
            self.0.manifest.capture = capture;
        }
        self.0.manifest.complete = complete;
        self.0.note_levels(staged, progress);
        self.0.write_manifest()
    }
}

/// One stored level of one camera.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct StoredLevel {
    /// The capture's level index; `null` for the floodlit (calibration) level.
    pub level: Option<u32>,
    pub grid: BlockGrid,
    /// Columns of the CSC matrix: every block id of the grid.
    pub blocks: u64,
    pub nnz: u64,
    /// Directory (relative to the store) of `indptr.npy`, `indices.npy`, `data.npy`
    /// and, for resuming, `summary.json` (the level summary the planner read) and
    /// `state.bin` (the camera pipeline's opaque checkpoint).
    pub path: String,
    /// `summary.json` and `state.bin` are stored.
    #[serde(default)]
    pub checkpoint: bool,
}

/// Where a sub-view lies in its physical camera's frame.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SubviewOf {
    pub camera: String,
    pub x: u32,
    pub y: u32,
}

impl StoredCamera {
    /// A camera with nothing stored yet.
    pub fn new(name: String, width: u32, height: u32) -> Self {
        StoredCamera {
            name,
            width,
            height,
            pose: None,
            subview: None,
            flood: None,
            levels: Vec::new(),
        }
    }
}

/// A level every camera has stored: where a resumed capture continues.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LevelProgress {
    /// `null` for the calibration level.
    pub level: Option<u32>,
    /// The frame number the next frame gets (simulated noise follows it).
    pub next_frame_id: u64,
    /// Patterns shown and exposures taken per camera so far.
    pub patterns: u64,
    pub frames: u64,
    /// The level's figures (absent for calibration).
    pub stats: Option<crate::capture::LevelStats>,
    /// No level is captured after this one: a resumed capture only finishes
    /// (renormalisation, `complete`). The capture's last level, as planned,
    /// is stored without checkpoints.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub last: bool,
}

/// A capture appended to a store.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct AppendedCapture {
    /// Index of its first camera in `cameras`.
    pub first_camera: usize,
    pub cameras: usize,
    pub rig_config: String,
}

/// What the capture was and when.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct CaptureInfo {
    /// The capture settings (scheme and thresholds, bracket, noise floor rule).
    pub settings: Option<crate::capture::CaptureSettings>,
    pub started_unix_s: Option<f64>,
    pub finished_unix_s: Option<f64>,
    /// Per camera: dark noise (DN) and HDR noise floor, from calibration.
    pub dark_noise_dn: Vec<f32>,
    pub noise_floor: Vec<f32>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct StoredCamera {
    pub name: String,
    pub width: u32,
    pub height: u32,
    /// Where the camera stands, if the rig config (or the simulated world) says.
    #[serde(default)]
    pub pose: Option<crate::sim::CameraPose>,
    /// For a sub-view (one mirror of a mirror array): the physical camera and
    /// the rectangle's top-left corner in its frame.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub subview: Option<SubviewOf>,
    /// The merged floodlit image, `(height, width, 3)` float32, if stored.
    pub flood: Option<String>,
    pub levels: Vec<StoredLevel>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    pub format: String,
    pub version: u32,
    pub software: String,
    pub projector: ProjectorSize,
    /// The rig config the capture ran with (TOML).
    pub rig_config: String,
    pub cameras: Vec<StoredCamera>,
    #[serde(default)]
    pub capture: CaptureInfo,
    /// Levels every camera has stored, in order (of the latest capture).
    #[serde(default)]
    pub progress: Vec<LevelProgress>,
    /// Captures appended to the first (a camera moved to a new pose, the
    /// paper's gantry): the cameras each added, and its rig config. `capture`
    /// and `progress` describe the latest.
    #[serde(default)]
    pub appended: Vec<AppendedCapture>,
    /// Every level of every camera is stored.
    pub complete: bool,
}

/// A store: a local directory, or (with the `s3` feature) a prefix of an
/// S3-compatible bucket named `s3://bucket/prefix`.
#[derive(Clone)]
pub struct Store {
    dir: PathBuf,
    backend: Backend,
    pub manifest: Manifest,
}

impl Store {
    /// Creates a new, empty store. Refuses a directory that already holds one.
    pub fn create(
        dir: &Path,
        projector: ProjectorSize,
        cameras: &[StoredCamera],
        rig_config: String,
    ) -> Result<Store, StoreError> {
        let backend = Backend::at(dir)?;
        if backend.exists(MANIFEST)? {
            return Err(serr(
                dir,
                "already holds a store (choose another directory, or resume it)",
            ));
        }
        let store = Store {
            dir: dir.to_path_buf(),
            backend,
            manifest: Manifest {
                format: FORMAT.into(),
                version: FORMAT_VERSION,
                software: crate::VERSION.into(),
                projector,
                rig_config,
                cameras: cameras.to_vec(),
                capture: CaptureInfo::default(),
                progress: Vec::new(),
                appended: Vec::new(),
                complete: false,
            },
        };
        store.write_manifest()?;
        Ok(store)
    }

    /// Opens an existing store and checks its manifest.
    pub fn open(dir: &Path) -> Result<Store, StoreError> {
        let path = dir.join(MANIFEST);
        let backend = Backend::at(dir)?;
        let text = String::from_utf8(backend.get(MANIFEST)?)
            .map_err(|_| serr(&path, "not a manifest: not UTF-8"))?;
        let manifest: Manifest =
            serde_json::from_str(&text).map_err(|e| serr(&path, format!("not a manifest: {e}")))?;
        if manifest.format != FORMAT || manifest.version != FORMAT_VERSION {
            return Err(serr(
                &path,
                format!(
                    "format {:?} version {}, this software reads {FORMAT:?} version {FORMAT_VERSION}",
                    manifest.format, manifest.version
                ),
            ));
        }
        let pr = manifest.projector;
        if pr.width == 0 || pr.height == 0 {
            return Err(serr(
                &path,
                format!(
                    "projector {}x{}: both sides must be positive",
                    pr.width, pr.height
                ),
            ));
        }
        let n = manifest.cameras.len();
        for (i, a) in manifest.appended.iter().enumerate() {
            if a.first_camera
                .checked_add(a.cameras)
                .is_none_or(|end| end > n)
            {
                return Err(serr(
                    &path,
                    format!(
                        "appended[{i}]: {} cameras from camera {}, the store has {n}",
                        a.cameras, a.first_camera
                    ),
                ));
            }
        }
        for c in &manifest.cameras {
            for p in c.flood.iter().chain(c.levels.iter().map(|l| &l.path)) {
                let rel = Path::new(p);
                if rel.is_absolute() || rel.components().any(|c| !matches!(c, Component::Normal(_)))
                {
                    return Err(serr(&path, format!("path {p:?} leaves the store")));
                }
            }
        }
        Ok(Store {
            dir: dir.to_path_buf(),
            backend,
            manifest,
        })
    }

    pub fn dir(&self) -> &Path {
        &self.dir
    }

    fn camera_dir(camera: usize) -> String {
        format!("cameras/{camera:03}")
    }

    fn check_camera(&self, camera: usize) -> Result<&StoredCamera, StoreError> {
        self.manifest.cameras.get(camera).ok_or_else(|| {
            serr(
                &self.dir,
                format!(
                    "camera {camera} is not in the store ({} cameras)",
                    self.manifest.cameras.len()
                ),
            )
        })
    }

    /// Stores one level of one camera durably, then records it in the manifest.
    /// `level` is the capture's level index or [`CALIBRATION_LEVEL`];
    /// `checkpoint` is the level summary and the pipeline state to resume from.
    pub fn write_level(
        &mut self,
        camera: usize,
        level: u32,
        m: &LevelMatrix,
        checkpoint: Option<(&crate::acquisition::LevelSummary, &[u8])>,
    ) -> Result<(), StoreError> {
        self.write_levels(&[LevelWrite {
            camera,
            level,
            matrix: m,
            checkpoint,
            flood: None,
        }])
    }

    /// Stores a level of several cameras at once: every file is written and
    /// fsynced (the fsyncs in parallel, which lets the file system commit them
    /// together), then the manifest names them all in one replacement. The
    /// same guarantee as one [`Self::write_level`] at a time (a crash leaves
    /// the old manifest or one naming only whole files) at the cost of a few
    /// fsyncs instead of a dozen per camera. On an error nothing is recorded.
    pub fn write_levels(&mut self, writes: &[LevelWrite<'_>]) -> Result<(), StoreError> {
        let staged = self.stage_levels(writes)?;
        staged.write()?;
        self.commit_levels(staged, None)
    }

    /// [`Self::write_levels`] in three steps, so that the slow one (writing
    /// and fsyncing the files: [`StagedLevels::write`]) can run on another
    /// thread while the store is used: this checks the levels and encodes
    /// their files.
    pub fn stage_levels(&self, writes: &[LevelWrite<'_>]) -> Result<StagedLevels, StoreError> {
        let mut files: Vec<File> = Vec::new();
        let mut stored = Vec::with_capacity(writes.len());
        for w in writes {
            let (f, s) = self.level_files(w)?;
            files.extend(f);
            stored.push((w.camera, s, w.flood.is_some()));
        }
        Ok(StagedLevels {
            backend: self.backend.clone(),
            files,
            stored,
        })
    }

    /// A copy of this store, to stage, write and commit levels on another
    /// thread while this one goes on ([`Stager`]).
    pub fn stager(&self) -> Stager {
        Stager(self.clone())
    }

    /// Records levels whose files [`StagedLevels::write`] made durable, and
    /// with them `progress` (see [`Self::record_progress`]): one manifest
    /// replacement names them all.
    pub fn commit_levels(
        &mut self,
        staged: StagedLevels,
        progress: Option<LevelProgress>,
    ) -> Result<(), StoreError> {
        self.note_levels(&staged, progress);
        self.write_manifest()
    }

    /// [`Self::commit_levels`] in memory only: for levels whose manifest a
    /// [`Stager`] of this store wrote ([`Stager::commit_levels`]).
    pub fn note_levels(&mut self, staged: &StagedLevels, progress: Option<LevelProgress>) {
        if let Some(p) = progress {
            self.manifest.progress.retain(|q| q.level != p.level);
            self.manifest.progress.push(p);
        }
        for (camera, s, flood) in &staged.stored {
            let cam = &mut self.manifest.cameras[*camera];
            if *flood {
                cam.flood = Some(Self::flood_key(*camera));
            }
            cam.levels.retain(|l| l.level != s.level);
            cam.levels.push(s.clone());
            cam.levels
                .sort_by_key(|l| l.level.map(|v| v as i64).unwrap_or(-1));
        }
    }

    /// The files of one camera's level (and its floodlit image), checked
    /// against the camera and the grid, and the manifest entry naming them.
    fn level_files(&self, w: &LevelWrite<'_>) -> Result<(Vec<File>, StoredLevel), StoreError> {
        let LevelWrite {
            camera,
            level,
            matrix: m,
            checkpoint,
            flood,
        } = *w;
        let cam = self.check_camera(camera)?;
        let pixels = cam.width as u64 * cam.height as u64;
        let grid = m.grid();
        let blocks = grid.id_count(self.manifest.projector);
        let name = if level == CALIBRATION_LEVEL {
            "calibration".to_string()
        } else {
            format!("level-{level:02}")
        };
        let rel = format!("{}/{name}", Self::camera_dir(camera));
        let dir = self.dir.join(&rel);
        // Full CSC indptr over every block id of the grid.
        let mut indptr = vec![0u64; blocks as usize + 1];
        for (i, &b) in m.blocks.iter().enumerate() {
            if b as u64 >= blocks {
                return Err(serr(&dir, format!("block {b} outside the grid's {blocks}")));
            }
            indptr[b as usize + 1] = m.indptr[i + 1] - m.indptr[i];
        }
        for i in 0..blocks as usize {
            indptr[i + 1] += indptr[i];
        }
        if let Some(&p) = m.pixels.iter().find(|&&p| p as u64 >= pixels) {
            return Err(serr(&dir, format!("camera pixel {p} outside {pixels}")));
        }
        let nnz = m.pixels.len();
        let mut files = Vec::with_capacity(6);
        if let Some(flood) = flood {
            files.push(self.flood_file(camera, flood)?);
        }
        files.push((
            format!("{rel}/indptr.npy"),
            npy(
                "<u8",
                &[indptr.len()],
                bytes_of(&indptr, |v| v.to_le_bytes()),
            ),
        ));
        files.push((
            format!("{rel}/indices.npy"),
            npy("<u4", &[nnz], bytes_of(&m.pixels, |v| v.to_le_bytes())),
        ));
        let flat: Vec<f32> = m.values.iter().flatten().copied().collect();
        files.push((
            format!("{rel}/data.npy"),
            npy("<f4", &[nnz, 3], bytes_of(&flat, |v| v.to_le_bytes())),
        ));
        if let Some((summary, state)) = checkpoint {
            let json = serde_json::to_vec(summary).expect("summary serialises");
            files.push((format!("{rel}/summary.json"), json));
            files.push((format!("{rel}/state.bin"), state.to_vec()));
        }
        let stored = StoredLevel {
            level: (level != CALIBRATION_LEVEL).then_some(level),
            grid,
            blocks,
            nnz: nnz as u64,
            path: rel,
            checkpoint: checkpoint.is_some(),
        };
        Ok((files, stored))
    }

    /// Replaces the values of a stored level (same entries), e.g. after energy
    /// renormalisation; the file is replaced atomically.
    pub fn replace_values(
        &mut self,
        camera: usize,
        level: Option<u32>,
        m: &LevelMatrix,
    ) -> Result<(), StoreError> {
        let cam = self.check_camera(camera)?;
        let l = cam
            .levels
            .iter()
            .find(|l| l.level == level)
            .ok_or_else(|| serr(&self.dir, format!("camera {camera} has no level {level:?}")))?;
        let key = format!("{}/data.npy", l.path);
        let path = self.dir.join(&key);
        if l.nnz != m.nnz() as u64 {
            return Err(serr(
                &path,
                format!("{} values for a level of {} entries", m.nnz(), l.nnz),
            ));
        }
        let flat: Vec<f32> = m.values.iter().flatten().copied().collect();
        self.backend.put(
            &key,
            &npy("<f4", &[m.nnz(), 3], bytes_of(&flat, |v| v.to_le_bytes())),
        )
    }

    /// Stores a camera's merged floodlit image.
    pub fn write_flood(&mut self, camera: usize, flood: &[Rgb]) -> Result<(), StoreError> {
        let (key, bytes) = self.flood_file(camera, flood)?;
        self.backend.put(&key, &bytes)?;
        self.manifest.cameras[camera].flood = Some(key);
        self.write_manifest()
    }

    fn flood_key(camera: usize) -> String {
        format!("{}/flood.npy", Self::camera_dir(camera))
    }

    /// A camera's floodlit image as a file, checked against its size.
    fn flood_file(&self, camera: usize, flood: &[Rgb]) -> Result<File, StoreError> {
        let cam = self.check_camera(camera)?;
        let (w, h) = (cam.width as usize, cam.height as usize);
        let rel = Self::flood_key(camera);
        if flood.len() != w * h {
            return Err(serr(
                &self.dir.join(&rel),
                format!(
                    "floodlit image of {} pixels for a {w}x{h} camera",
                    flood.len()
                ),
            ));
        }
        let flat: Vec<f32> = flood.iter().flatten().copied().collect();
        let bytes = npy("<f4", &[h, w, 3], bytes_of(&flat, |v| v.to_le_bytes()));
        Ok((rel, bytes))
    }

    /// Appends the cameras of a new capture (same projector) to a complete
    /// store; returns the index of the first. The store is then the new
    /// capture's: progress starts empty and `complete` is false until it ends.
    pub fn append_capture(
        &mut self,
        cameras: &[StoredCamera],
        rig_config: String,
    ) -> Result<usize, StoreError> {
        if !self.manifest.complete {
            return Err(serr(
                &self.dir.join(MANIFEST),
                "the capture in this store is not complete: resume it before appending",
            ));
        }
        let first = self.manifest.cameras.len();
        self.manifest.cameras.extend(cameras.iter().cloned());
        self.manifest.appended.push(AppendedCapture {
            first_camera: first,
            cameras: cameras.len(),
            rig_config,
        });
        self.manifest.progress.clear();
        self.manifest.capture = CaptureInfo::default();
        self.manifest.complete = false;
        self.write_manifest()?;
        Ok(first)
    }

    /// The first camera and the rig config of the latest capture.
    pub fn latest_capture(&self) -> (usize, &str) {
        match self.manifest.appended.last() {
            Some(a) => (a.first_camera, &a.rig_config),
            None => (0, &self.manifest.rig_config),
        }
    }

    /// Records that every camera stored `p.level`.
    pub fn record_progress(&mut self, p: LevelProgress) -> Result<(), StoreError> {
        self.manifest.progress.retain(|q| q.level != p.level);
        self.manifest.progress.push(p);
        self.write_manifest()
    }

    /// Forgets everything after the last level every camera stored (what a
    /// crashed capture left half done), so a resumed capture rewrites it.
    pub fn truncate_to_progress(&mut self) -> Result<(), StoreError> {
        let done: Vec<Option<u32>> = self.manifest.progress.iter().map(|p| p.level).collect();
        let first = self.latest_capture().0;
        for c in &mut self.manifest.cameras[first..] {
            c.levels.retain(|l| done.contains(&l.level));
        }
        self.manifest.complete = false;
        self.write_manifest()
    }

    /// A stored level's summary and pipeline state.
    pub fn read_checkpoint(
        &self,
        camera: usize,
        level: Option<u32>,
    ) -> Result<(crate::acquisition::LevelSummary, Vec<u8>), StoreError> {
        let cam = self.check_camera(camera)?;
        let l = cam
            .levels
            .iter()
            .find(|l| l.level == level && l.checkpoint)
            .ok_or_else(|| {
                serr(
                    &self.dir.join(MANIFEST),
                    format!("camera {camera} has no checkpoint of level {level:?}"),
                )
            })?;
        let key = format!("{}/summary.json", l.path);
        let text = self.backend.get(&key)?;
        let summary =
            serde_json::from_slice(&text).map_err(|e| serr(&self.dir.join(&key), e.to_string()))?;
        let state = self.backend.get(&format!("{}/state.bin", l.path))?;
        Ok((summary, state))
    }

    pub fn mark_complete(&mut self) -> Result<(), StoreError> {
        self.manifest.complete = true;
        self.write_manifest()
    }

    fn write_manifest(&self) -> Result<(), StoreError> {
        let text = serde_json::to_string_pretty(&self.manifest).expect("manifest serialises");
        self.backend.put(MANIFEST, text.as_bytes())
    }

    /// Reads one stored level back.
    pub fn read_level(
        &self,
        camera: usize,
        level: &StoredLevel,
    ) -> Result<LevelMatrix, StoreError> {
        let cam = self.check_camera(camera)?;
        let pixels = cam.width as u64 * cam.height as u64;
        let dir = self.dir.join(&level.path);
        level.grid.check(self.manifest.projector).map_err(|e| {
            serr(
                &self.dir.join(MANIFEST),
                format!("{}: grid {:?}: {e}", level.path, level.grid),
            )
        })?;
        let expect_blocks = level.grid.id_count(self.manifest.projector);
        if level.blocks != expect_blocks {
            return Err(serr(
                &self.dir.join(MANIFEST),
                format!(
                    "{}: {} blocks, its grid has {expect_blocks}",
                    level.path, level.blocks
                ),
            ));
        }
        let indptr: Vec<u64> = read_npy::<u64, 8>(
            &self.backend,
            &format!("{}/indptr.npy", level.path),
            "<u8",
            &[expect_blocks as usize + 1],
            |b| u64::from_le_bytes(b.try_into().unwrap()),
        )?;
        let nnz = level.nnz as usize;
        let pix: Vec<u32> = read_npy::<u32, 4>(
            &self.backend,
            &format!("{}/indices.npy", level.path),
            "<u4",
            &[nnz],
            |b| u32::from_le_bytes(b.try_into().unwrap()),
        )?;
        let data: Vec<f32> = read_npy::<f32, 4>(
            &self.backend,
            &format!("{}/data.npy", level.path),
            "<f4",
            &[nnz, 3],
            |b| f32::from_le_bytes(b.try_into().unwrap()),
        )?;
        let ip = dir.join("indptr.npy");
        if indptr[0] != 0
            || *indptr.last().unwrap() != nnz as u64
            || indptr.windows(2).any(|w| w[0] > w[1])
        {
            return Err(serr(
                &ip,
                "indptr is not a CSC pointer array for the stored entries",
            ));
        }
        if let Some(&p) = pix.iter().find(|&&p| p as u64 >= pixels) {
            return Err(serr(
                &dir.join("indices.npy"),
                format!("camera pixel {p} outside the camera's {pixels}"),
            ));
        }
        let mut m = LevelMatrix {
            grid: Some(level.grid),
            indptr: vec![0],
            ..Default::default()
        };
        for b in 0..expect_blocks as usize {
            let (s, e) = (indptr[b] as usize, indptr[b + 1] as usize);
            if e > s {
                m.blocks.push(b as u32);
                m.indptr.push(e as u64);
            }
        }
        m.pixels = pix;
        m.values = data.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect();
        Ok(m)
    }

    /// The whole stored T.
    /// Every stored camera as a virtual projector (its size and pose), for
    /// relighting with light fields.
    pub fn virtual_projectors(&self) -> Vec<crate::lightfield::VirtualProjector> {
        self.manifest
            .cameras
            .iter()
            .map(|c| crate::lightfield::VirtualProjector {
                width: c.width,
                height: c.height,
                pose: c.pose.clone(),
            })
            .collect()
    }

    pub fn read_transport(&self) -> Result<Transport, StoreError> {
        let mut t = Transport {
            projector: self.manifest.projector,
            cameras: Vec::new(),
        };
        for (i, c) in self.manifest.cameras.iter().enumerate() {
            let mut ct = CameraTransport::new(c.width, c.height);
            for l in &c.levels {
                let m = self.read_level(i, l)?;
                if m.nnz() > 0 {
                    ct.levels.push(m);
                }
            }
            t.cameras.push(ct);
        }
        Ok(t)
    }

    /// A camera's floodlit image, if stored.
    pub fn read_flood(&self, camera: usize) -> Result<Option<Vec<Rgb>>, StoreError> {
        let cam = self.check_camera(camera)?;
        let Some(rel) = &cam.flood else {
            return Ok(None);
        };
        let (w, h) = (cam.width as usize, cam.height as usize);
        let data: Vec<f32> = read_npy::<f32, 4>(&self.backend, rel, "<f4", &[h, w, 3], |b| {
            f32::from_le_bytes(b.try_into().unwrap())
        })?;
        Ok(Some(
            data.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect(),
        ))
    }
}

pub(crate) fn bytes_of<T: Copy, const N: usize>(v: &[T], f: impl Fn(T) -> [u8; N]) -> Vec<u8> {
    let mut out = Vec::with_capacity(v.len() * N);
    for &x in v {
        out.extend_from_slice(&f(x));
    }
    out
}

/// An `.npy` (version 1.0, C order) of `descr` holding `data`.
pub(crate) fn npy(descr: &str, shape: &[usize], data: Vec<u8>) -> Vec<u8> {
    let shape = match shape {
        [one] => format!("({one},)"),
        _ => format!(
            "({})",
            shape
                .iter()
                .map(|d| d.to_string())
                .collect::<Vec<_>>()
                .join(", ")
        ),
    };
    let mut dict = format!("{{'descr': '{descr}', 'fortran_order': False, 'shape': {shape}, }}");
    let total = 10 + dict.len() + 1;
    dict.extend(std::iter::repeat_n(' ', (64 - total % 64) % 64));
    dict.push('\n');
    let mut out = Vec::with_capacity(10 + dict.len() + data.len());
    out.extend_from_slice(b"\x93NUMPY\x01\x00");
    out.extend_from_slice(&(dict.len() as u16).to_le_bytes());
    out.extend_from_slice(dict.as_bytes());
    out.extend_from_slice(&data);
    out
}

/// Reads an `.npy` that must have dtype `descr` and shape `shape`.
fn read_npy<T, const N: usize>(
    backend: &Backend,
    key: &str,
    descr: &str,
    shape: &[usize],
    f: impl Fn(&[u8]) -> T,
) -> Result<Vec<T>, StoreError> {
    let path = backend.name(key);
    let bytes = backend.get(key)?;
    let header = crate::io::read_npy_header_from(&path, &mut &bytes[..])
        .map_err(|e| serr(&path, e.to_string()))?;
    if header.descr != descr || header.fortran_order || header.shape != shape {
        return Err(serr(
            &path,
            format!(
                "holds {} {:?}{}, the manifest says {descr} {shape:?}",
                header.descr,
                header.shape,
                if header.fortran_order {
                    " (Fortran order)"
                } else {
                    ""
                }
            ),
        ));
    }
    // The shape comes from the manifest and the file: its size may not fit a usize.
    let size = shape
        .iter()
        .try_fold(N, |acc, &d| acc.checked_mul(d))
        .ok_or_else(|| serr(&path, format!("shape {shape:?} is too large")))?;
    let data = &bytes[(header.data_offset as usize).min(bytes.len())..];
    if data.len() != size {
        return Err(serr(
            &path,
            format!(
                "truncated or padded: {} data bytes, {size} expected",
                data.len(),
            ),
        ));
    }
    Ok(data.chunks_exact(N).map(f).collect())
}

/// Writes files by temp file, fsync and rename: every temp file is written,
/// then all are fsynced (in parallel: concurrent fsyncs share the file
/// system's journal commits, about ten times fewer waits than one at a time
/// on ext4), then renamed. The files are created and written on the threads
/// that fsync them, all before any fsync: on one thread, creating and
/// writing the orchestration bench's last level (80 files) took about 3 ms of
/// the 11-14 ms its files took; so, a median 10.3 ms against 11.5 (six
/// debug-logged captures each). On an error the temp files are removed and
/// no file is replaced.
fn write_all_durable(files: &[(PathBuf, &[u8])]) -> Result<(), StoreError> {
    let tmp = |p: &Path| p.with_extension("tmp");
    let cleanup = || {
        for (p, _) in files {
            let _ = std::fs::remove_file(tmp(p));
        }
    };
    let write = |(path, bytes): &(PathBuf, &[u8])| {
        std::fs::File::create(tmp(path))
            .and_then(|mut f| f.write_all(bytes).map(|()| f))
            .map_err(|e| serr(path, format!("write failed: {e}")))
    };
    let written = if files.len() <= 1 {
        files.iter().try_for_each(|file| {
            write(file)?
                .sync_all()
                .map_err(|e| serr(&file.0, format!("write failed: fsync: {e}")))
        })
    } else {
        let per = files.len().div_ceil(IO_THREADS);
        let chunks: Vec<&[(PathBuf, &[u8])]> = files.chunks(per).collect();
        let barrier = std::sync::Barrier::new(chunks.len());
        let failed = std::sync::atomic::AtomicBool::new(false);
        std::thread::scope(|s| {
            let workers: Vec<_> = chunks
                .iter()
                .map(|chunk| {
                    let (barrier, failed) = (&barrier, &failed);
                    s.spawn(move || {
                        let handles: Result<Vec<std::fs::File>, StoreError> =
                            chunk.iter().map(write).collect();
                        if handles.is_err() {
                            failed.store(true, std::sync::atomic::Ordering::Relaxed);
                        }
                        // Every file written before the first fsync.
                        barrier.wait();
                        let handles = handles?;
                        if failed.load(std::sync::atomic::Ordering::Relaxed) {
                            return Ok(());
                        }
                        chunk.iter().zip(&handles).try_for_each(|((path, _), f)| {
                            f.sync_all()
                                .map_err(|e| serr(path, format!("write failed: fsync: {e}")))
                        })
                    })
                })
                .collect();
            workers
                .into_iter()
                .map(|w| w.join().expect("a store writing thread panicked"))
                .collect::<Result<Vec<()>, _>>()
                .map(|_| ())
        })
    };
    if let Err(e) = written {
        cleanup();
        return Err(e);
    }
    for (path, _) in files {
        if let Err(e) = std::fs::rename(tmp(path), path) {
            cleanup();
            return Err(serr(path, format!("write failed: rename: {e}")));
        }
    }
    Ok(())
}

/// Threads of the store's file writes and fsyncs.
const IO_THREADS: usize = 8;

/// Runs a blocking I/O job per item on up to eight threads; the first error.
fn in_parallel<T: Sync>(
    items: &[T],
    job: impl Fn(&T) -> Result<(), StoreError> + Sync,
) -> Result<(), StoreError> {
    if items.len() <= 1 {
        return items.iter().try_for_each(&job);
    }
    let per = items.len().div_ceil(IO_THREADS);
    std::thread::scope(|s| {
        let workers: Vec<_> = items
            .chunks(per)
            .map(|c| s.spawn(|| c.iter().try_for_each(&job)))
            .collect();
        workers
            .into_iter()
            .map(|w| w.join().expect("an fsync thread panicked"))
            .collect::<Result<Vec<()>, _>>()
            .map(|_| ())
    })
}

fn sync_dir(dir: &Path) -> Result<(), StoreError> {
    std::fs::File::open(dir)
        .and_then(|f| f.sync_all())
        .map_err(|e| serr(dir, format!("fsync of the directory failed: {e}")))
}

/// Where a store's files live.
#[derive(Clone)]
enum Backend {
    Local(PathBuf),
    #[cfg(feature = "s3")]
    S3(s3::Bucket),
}

impl Backend {
    fn at(dir: &Path) -> Result<Backend, StoreError> {
        let s = dir.to_string_lossy();
        if let Some(url) = s.strip_prefix("s3://") {
            #[cfg(feature = "s3")]
            return s3::Bucket::connect(url)
                .map(Backend::S3)
                .map_err(|e| serr(dir, e));
            #[cfg(not(feature = "s3"))]
            {
                let _ = url;
                return Err(serr(
                    dir,
                    "object storage needs the `s3` feature (cargo build --features coordinator/s3)",
                ));
            }
        }
        Ok(Backend::Local(dir.to_path_buf()))
    }

    /// A file's name in errors.
    fn name(&self, key: &str) -> PathBuf {
        match self {
            Backend::Local(d) => d.join(key),
            #[cfg(feature = "s3")]
            Backend::S3(b) => PathBuf::from(b.url(key)),
        }
    }

    /// Writes a file durably and atomically: temp file, fsync, rename, fsync of
    /// the directory (a PUT, on object storage, is atomic by itself).
    fn put(&self, key: &str, bytes: &[u8]) -> Result<(), StoreError> {
        self.put_many(&[(key, bytes)])
    }

    /// [`Self::put`] of several files, durable together: each is whole and
    /// in place when this returns, and their directories are fsynced (each
    /// once, and the parent of each, which holds a new directory's entry).
    fn put_many(&self, files: &[(&str, &[u8])]) -> Result<(), StoreError> {
        match self {
            Backend::Local(d) => {
                let mut dirs = std::collections::BTreeSet::new();
                let mut paths = Vec::with_capacity(files.len());
                for &(key, bytes) in files {
                    let path = d.join(key);
                    let parent = path.parent().expect("a store file has a directory");
                    if dirs.insert(parent.to_path_buf()) {
                        std::fs::create_dir_all(parent).map_err(|e| serr(parent, e.to_string()))?;
                        if let Some(up) = parent.parent().filter(|u| u.starts_with(d)) {
                            dirs.insert(up.to_path_buf());
                        }
                    }
                    paths.push((path, bytes));
                }
                write_all_durable(&paths)?;
                let dirs: Vec<PathBuf> = dirs.into_iter().collect();
                in_parallel(&dirs, |dir| sync_dir(dir))
            }
            #[cfg(feature = "s3")]
            Backend::S3(b) => files
                .iter()
                .try_for_each(|&(k, v)| b.put(k, v).map_err(|e| serr(&self.name(k), e))),
        }
    }

    fn get(&self, key: &str) -> Result<Vec<u8>, StoreError> {
        match self {
            Backend::Local(d) => {
                let path = d.join(key);
                std::fs::read(&path).map_err(|e| serr(&path, e.to_string()))
            }
            #[cfg(feature = "s3")]
            Backend::S3(b) => b
                .get(key)
                .and_then(|o| o.ok_or_else(|| "no such object".to_string()))
                .map_err(|e| serr(&self.name(key), e)),
        }
    }

    fn exists(&self, key: &str) -> Result<bool, StoreError> {
        match self {
            Backend::Local(d) => Ok(d.join(key).exists()),
            #[cfg(feature = "s3")]
            Backend::S3(b) => b
                .get(key)
                .map(|o| o.is_some())
                .map_err(|e| serr(&self.name(key), e)),
        }
    }
}

#[cfg(feature = "s3")]
mod s3 {
    //! An S3-compatible bucket through object_store, driven from a thread of
    //! its own so that the store stays synchronous (and callable from inside
    //! or outside a tokio runtime). Credentials and endpoint come from the
    //! usual `AWS_*` environment variables (`AWS_ENDPOINT`, `AWS_ALLOW_HTTP`,
    //! `AWS_ACCESS_KEY_ID`, `AWS_SECRET_ACCESS_KEY`, `AWS_DEFAULT_REGION`).

    use object_store::{path::Path as Key, ObjectStoreExt, PutPayload};
    use std::sync::mpsc;

    enum Op {
        Put(String, Vec<u8>),
        Get(String),
    }

    type Reply = Result<Option<Vec<u8>>, String>;

    #[derive(Clone)]
    pub struct Bucket {
        bucket: String,
        prefix: String,
        jobs: mpsc::Sender<(Op, mpsc::Sender<Reply>)>,
    }

    impl Bucket {
        /// `url` is `bucket/prefix` (what follows `s3://`).
        pub fn connect(url: &str) -> Result<Bucket, String> {
            let (bucket, prefix) = url.split_once('/').unwrap_or((url, ""));
            if bucket.is_empty() {
                return Err("an object store URL is s3://bucket/prefix".into());
            }
            let store = object_store::aws::AmazonS3Builder::from_env()
                .with_bucket_name(bucket)
                .build()
                .map_err(|e| format!("object storage: {e}"))?;
            let (jobs, rx) = mpsc::channel::<(Op, mpsc::Sender<Reply>)>();
            std::thread::Builder::new()
                .name("object-store".into())
                .spawn(move || {
                    let rt = tokio::runtime::Builder::new_current_thread()
                        .enable_all()
                        .build()
                        .expect("a runtime for object storage");
                    for (op, reply) in rx {
                        let r = rt.block_on(async {
                            match op {
                                Op::Put(k, v) => store
                                    .put(&Key::from(k), PutPayload::from(v))
                                    .await
                                    .map(|_| None)
                                    .map_err(|e| e.to_string()),
                                Op::Get(k) => match store.get(&Key::from(k)).await {
                                    Ok(r) => r
                                        .bytes()
                                        .await
                                        .map(|b| Some(b.to_vec()))
                                        .map_err(|e| e.to_string()),
                                    Err(object_store::Error::NotFound { .. }) => Ok(None),
                                    Err(e) => Err(e.to_string()),
                                },
                            }
                        });
                        let _ = reply.send(r);
                    }
                })
                .map_err(|e| e.to_string())?;
            Ok(Bucket {
                bucket: bucket.into(),
                prefix: prefix.trim_matches('/').into(),
                jobs,
            })
        }

        fn key(&self, key: &str) -> String {
            if self.prefix.is_empty() {
                key.into()
            } else {
                format!("{}/{key}", self.prefix)
            }
        }

        pub fn url(&self, key: &str) -> String {
            format!("s3://{}/{}", self.bucket, self.key(key))
        }

        fn call(&self, op: Op) -> Reply {
            let (tx, rx) = mpsc::channel();
            self.jobs
                .send((op, tx))
                .map_err(|_| "the object store thread stopped".to_string())?;
            rx.recv()
                .map_err(|_| "the object store thread stopped".to_string())?
        }

        pub fn put(&self, key: &str, bytes: &[u8]) -> Result<(), String> {
            self.call(Op::Put(self.key(key), bytes.to_vec()))
                .map(|_| ())
        }

        pub fn get(&self, key: &str) -> Result<Option<Vec<u8>>, String> {
            self.call(Op::Get(self.key(key)))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::acquisition::{LevelEntries, TransportEntry};

    /// Writes a `store` fuzz input (see `fuzz/src/lib.rs`: the manifest, then
    /// each file after "\n%%file PATH\n") into a fresh directory.
    fn unpack(name: &str, input: &[u8]) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("store-fuzz-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let sep = b"\n%%file ";
        let mut parts = Vec::new();
        let mut rest = input;
        while let Some(i) = rest.windows(sep.len()).position(|w| w == sep) {
            parts.push(&rest[..i]);
            rest = &rest[i + sep.len()..];
        }
        parts.push(rest);
        std::fs::write(dir.join(MANIFEST), parts[0]).unwrap();
        for part in &parts[1..] {
            let nl = part.iter().position(|&b| b == b'\n').unwrap();
            let path = dir.join(std::str::from_utf8(&part[..nl]).unwrap());
            std::fs::create_dir_all(path.parent().unwrap()).unwrap();
            std::fs::write(path, &part[nl + 1..]).unwrap();
        }
        dir
    }

    /// Manifests a disk may hold that the reader panicked on (found writing
    /// `fuzz/fuzz_targets/store.rs`): a quad level past 31 (shift overflow)
    /// and squares of size 0 (division by zero) in a level's grid, an appended
    /// capture past the cameras (slice out of range when resuming), and a
    /// level of 2^62 entries whose file says so too (size overflow).
    #[test]
    fn fuzz_regression_manifests_give_errors() {
        let cases: [(&str, &[u8], &str); 4] = [
            (
                "quad",
                include_bytes!("../tests/fuzz-regressions/store-quad-level-40.bin"),
                "quad level 40; the projector's finest is 2",
            ),
            (
                "square",
                include_bytes!("../tests/fuzz-regressions/store-square-size-0.bin"),
                "squares of size 0",
            ),
            (
                "appended",
                include_bytes!("../tests/fuzz-regressions/store-appended-past-cameras.bin"),
                "appended[0]: 1 cameras from camera 5, the store has 1",
            ),
            (
                "nnz",
                include_bytes!("../tests/fuzz-regressions/store-nnz-overflow.bin"),
                "l/indices.npy: shape [4611686018427387904] is too large",
            ),
        ];
        for (name, input, want) in cases {
            let dir = unpack(name, input);
            let e = match Store::open(&dir) {
                Err(e) => e,
                Ok(mut s) => {
                    let e = s.read_transport().unwrap_err();
                    assert!(s.truncate_to_progress().is_ok());
                    e
                }
            };
            assert!(e.to_string().contains(want), "{name}: {e}");
            std::fs::remove_dir_all(&dir).unwrap();
        }
    }

    /// Several cameras' levels in one write, as the coordinator stores them
    /// while the next level is captured: the files durable first, named by
    /// the manifest only at the commit (a crash before it leaves the store
    /// as it was), and a level that does not fit its camera records nothing.
    #[test]
    fn levels_written_together_appear_only_when_committed() {
        let dir = std::env::temp_dir().join(format!("store-staged-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let p = ProjectorSize::new(8, 6);
        let cams = [
            StoredCamera::new("a".into(), 4, 3),
            StoredCamera::new("b".into(), 2, 2),
        ];
        let mut s = Store::create(&dir, p, &cams, String::new()).unwrap();
        let level = |pixel: u32, v: f32| {
            LevelMatrix::from_entries(LevelEntries {
                grid: BlockGrid::Quad { level: 1 },
                entries: vec![
                    TransportEntry {
                        block: 3,
                        pixel,
                        rgb: [v, 2.0 * v, 3.0 * v],
                    },
                    TransportEntry {
                        block: 0,
                        pixel: 1,
                        rgb: [v, v, v],
                    },
                ],
            })
        };
        let (ma, mb) = (level(11, 1.0), level(3, 0.5));
        let summary = crate::acquisition::LevelSummary::default();
        let flood = vec![[0.25f32, 0.5, 1.0]; 4];
        let writes = [
            LevelWrite {
                camera: 0,
                level: 0,
                matrix: &ma,
                checkpoint: Some((&summary, b"state a")),
                flood: None,
            },
            LevelWrite {
                camera: 1,
                level: 0,
                matrix: &mb,
                checkpoint: Some((&summary, b"state b")),
                flood: Some(&flood),
            },
        ];
        let staged = s.stage_levels(&writes).unwrap();
        staged.write().unwrap();
        // Written, not committed: what a crash here leaves.
        let before = Store::open(&dir).unwrap();
        assert!(before.manifest.cameras.iter().all(|c| c.levels.is_empty()));
        assert!(before.manifest.progress.is_empty());
        assert!(dir.join("cameras/001/level-00/data.npy").exists());
        let progress = LevelProgress {
            level: Some(0),
            next_frame_id: 7,
            patterns: 4,
            frames: 8,
            stats: None,
            last: false,
        };
        s.commit_levels(staged, Some(progress.clone())).unwrap();
        let mut s = Store::open(&dir).unwrap();
        let t = s.read_transport().unwrap();
        assert_eq!(t.cameras[0].levels, vec![ma.clone()]);
        assert_eq!(t.cameras[1].levels, vec![mb.clone()]);
        assert_eq!(s.read_flood(1).unwrap().unwrap(), flood);
        assert_eq!(s.read_flood(0).unwrap(), None);
        assert_eq!(s.read_checkpoint(1, Some(0)).unwrap().1, b"state b");
        assert_eq!(s.manifest.progress, vec![progress]);
        // Camera b has 4 pixels: pixel 11 is outside it, and neither level
        // of this write is staged.
        let bad = [
            LevelWrite {
                camera: 0,
                level: 1,
                ..writes[0]
            },
            LevelWrite {
                camera: 1,
                level: 1,
                matrix: &ma,
                ..writes[1]
            },
        ];
        let e = s.stage_levels(&bad).err().unwrap().to_string();
        assert!(
            e.contains("cameras/001/level-01") && e.contains("pixel 11 outside 4"),
            "{e}"
        );
        assert_eq!(Store::open(&dir).unwrap().manifest, s.manifest);
        assert!(s.manifest.cameras.iter().all(|c| c.levels.len() == 1));
        // The same on a thread of its own (a `Stager`, as the coordinator
        // stores levels): level 1 staged, written and committed there, with
        // the progress entry and the capture's description the store has
        // when the thread asks; the store then notes the same levels in
        // memory, and its manifest is the one on disk. The level is the
        // capture's last: the same manifest marks the capture complete.
        let (m1a, m1b) = (level(5, 4.0), level(2, 8.0));
        let mut stager = s.stager();
        let (tx, rx) = std::sync::mpsc::channel::<(LevelProgress, CaptureInfo)>();
        let job = std::thread::spawn(move || {
            let writes = [
                LevelWrite {
                    camera: 0,
                    level: 1,
                    matrix: &m1a,
                    checkpoint: Some((&summary, b"state a1")),
                    flood: None,
                },
                LevelWrite {
                    camera: 1,
                    level: 1,
                    matrix: &m1b,
                    checkpoint: Some((&summary, b"state b1")),
                    flood: None,
                },
            ];
            let staged = stager.stage_levels(&writes).unwrap();
            staged.write().unwrap();
            let (progress, capture) = rx.recv().unwrap();
            stager
                .commit_levels(&staged, Some(progress), Some(capture), true)
                .unwrap();
            staged
        });
        s.manifest.capture.dark_noise_dn = vec![1.5, 2.5];
        let progress = LevelProgress {
            level: Some(1),
            next_frame_id: 20,
            patterns: 9,
            frames: 30,
            stats: None,
            last: true,
        };
        assert!(!Store::open(&dir).unwrap().manifest.complete);
        tx.send((progress.clone(), s.manifest.capture.clone()))
            .unwrap();
        let staged = job.join().unwrap();
        s.note_levels(&staged, Some(progress.clone()));
        s.manifest.complete = true;
        let on_disk = Store::open(&dir).unwrap();
        assert!(on_disk.manifest.complete);
        assert_eq!(on_disk.manifest, s.manifest);
        assert_eq!(on_disk.manifest.capture.dark_noise_dn, vec![1.5, 2.5]);
        assert_eq!(on_disk.manifest.progress.last(), Some(&progress));
        let t = on_disk.read_transport().unwrap();
        assert_eq!(t.cameras[0].levels, vec![ma, level(5, 4.0)]);
        assert_eq!(t.cameras[1].levels, vec![mb, level(2, 8.0)]);
        assert_eq!(on_disk.read_checkpoint(1, Some(1)).unwrap().1, b"state b1");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn levels_round_trip_and_damage_is_named() {
        let dir = std::env::temp_dir().join(format!("store-test-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let p = ProjectorSize::new(8, 6);
        let mut s = Store::create(
            &dir,
            p,
            &[StoredCamera::new("cam0".into(), 4, 3)],
            String::new(),
        )
        .unwrap();
        let entries = vec![
            TransportEntry {
                block: 5,
                pixel: 2,
                rgb: [1.0, 2.0, 3.0],
            },
            TransportEntry {
                block: 0,
                pixel: 11,
                rgb: [0.5, 0.0, 0.25],
            },
            TransportEntry {
                block: 5,
                pixel: 0,
                rgb: [4.0, 5.0, 6.0],
            },
        ];
        let m = LevelMatrix::from_entries(LevelEntries {
            grid: BlockGrid::Quad { level: 2 },
            entries,
        });
        s.write_level(0, 1, &m, None).unwrap();
        let flood = vec![[0.5f32, 0.25, 1.0]; 12];
        s.write_flood(0, &flood).unwrap();
        assert!(Store::create(&dir, p, &[], String::new()).is_err());
        let s = Store::open(&dir).unwrap();
        let t = s.read_transport().unwrap();
        assert_eq!(t.cameras[0].levels, vec![m]);
        assert_eq!(s.read_flood(0).unwrap().unwrap(), flood);
        // A truncated data file is reported by name.
        let data = dir.join("cameras/000/level-01/data.npy");
        let len = std::fs::metadata(&data).unwrap().len();
        std::fs::OpenOptions::new()
            .write(true)
            .open(&data)
            .unwrap()
            .set_len(len - 4)
            .unwrap();
        let e = s.read_transport().unwrap_err().to_string();
        assert!(
            e.contains("level-01/data.npy") && e.contains("truncated"),
            "{e}"
        );
        // A truncated manifest, and one with a wrong dtype behind it, are named.
        let full = std::fs::read_to_string(dir.join(MANIFEST)).unwrap();
        std::fs::write(dir.join(MANIFEST), &full[..full.len() / 2]).unwrap();
        let e = Store::open(&dir).err().unwrap().to_string();
        assert!(e.contains("manifest.json: not a manifest"), "{e}");
        std::fs::write(dir.join(MANIFEST), &full).unwrap();
        let s = Store::open(&dir).unwrap();
        std::fs::copy(
            dir.join("cameras/000/level-01/indices.npy"),
            dir.join("cameras/000/level-01/indptr.npy"),
        )
        .unwrap();
        let e = s.read_transport().unwrap_err().to_string();
        assert!(e.contains("level-01/indptr.npy: holds <u4"), "{e}");
        // A manifest path leaving the store is refused.
        let text = std::fs::read_to_string(dir.join(MANIFEST))
            .unwrap()
            .replace("cameras/000/level-01", "../../etc");
        std::fs::write(dir.join(MANIFEST), text).unwrap();
        let e = Store::open(&dir).err().unwrap().to_string();
        assert!(e.contains("leaves the store"), "{e}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
