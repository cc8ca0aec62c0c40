//! Writes the seed corpora `fuzz/corpus/<target>/` from real data: a small
//! simulated capture (the demo rig shrunk to a 32x24 projector and two 16x12
//! cameras, hierarchical and fixed-blocks schemes) gives the level plans,
//! summaries, T entries and floodlit images; the messages, column blobs and
//! store files are what the real encoders and the real store write from them;
//! the config seeds are `configs/*.toml` as they are.
//!
//! `cargo run --manifest-path fuzz/Cargo.toml --example make_seeds` (from the
//! repository root, or give the corpus directory as the only argument).
//! Deterministic (the capture runs on one thread): running it again writes the
//! same files. Files already in a corpus directory that it does not write
//! (the crash inputs kept as regressions) are left alone.

use common::acquisition::{LevelPlan, LevelSummary, Scheme, TransportEntry};
use common::capture::{capture_in_process, CaptureEvent, LevelStats};
use common::column::{self, EncodeOptions, ValueFormat};
use common::config::RigConfig;
use common::geometry::{BlockGrid, ProjectorSize};
use common::pattern::{OffsetGrid, Pattern};
use common::store::{LevelProgress, Store, StoredCamera, MANIFEST};
use common::transport::LevelMatrix;
use common::wire::{self, *};
use dualphoto_fuzz::{column_prefix, join_store};
use std::path::{Path, PathBuf};

/// Entries of a column seed at most, and of a store seed's level.
const MAX_SEED_ENTRIES: usize = 160;

struct Run {
    cfg: RigConfig,
    plans: Vec<LevelPlan>,
    summaries: Vec<Vec<LevelSummary>>,
    capture: common::capture::Capture,
}

fn small_rig(scheme: Scheme) -> RigConfig {
    let mut cfg = RigConfig::demo();
    cfg.projector.width = 32;
    cfg.projector.height = 24;
    cfg.set_cameras(2, 16, 12);
    cfg.one_agent_per_camera();
    cfg.capture.scheme = scheme;
    cfg.capture.bracket.exposures_us = vec![1000, 8000];
    cfg.capture.dark_repeats = 1;
    // Parse what to_toml gives, so that the paths are what a peer receives.
    RigConfig::parse(&cfg.to_toml(), Path::new("/rig/rig.toml")).expect("the small rig is valid")
}

fn capture(scheme: Scheme) -> Run {
    let cfg = small_rig(scheme);
    let mut cams: Vec<_> = cfg
        .simulated_views(&[0, 1])
        .expect("the simulated world")
        .into_iter()
        .flatten()
        .map(|(_, c)| c)
        .collect();
    let mut plans = Vec::new();
    let mut summaries = Vec::new();
    let capture = capture_in_process(&mut cams, &cfg.capture, &mut |e| match e {
        CaptureEvent::LevelPlanned { plan } => plans.push(plan.clone()),
        CaptureEvent::LevelDone { summaries: s, .. } => summaries.push(s.to_vec()),
        _ => {}
    });
    Run {
        cfg,
        plans,
        summaries,
        capture,
    }
}

fn entries_of(m: &LevelMatrix) -> Vec<TransportEntry> {
    let mut out = Vec::new();
    for (i, &block) in m.blocks.iter().enumerate() {
        let (pixels, values) = m.column(i);
        for (&pixel, &rgb) in pixels.iter().zip(values) {
            out.push(TransportEntry { block, pixel, rgb });
        }
    }
    out
}

/// Writes `files` into `dir` (made if missing); returns how many.
fn write_all(dir: &Path, files: &[(String, Vec<u8>)]) -> usize {
    std::fs::create_dir_all(dir).unwrap();
    for (name, bytes) in files {
        std::fs::write(dir.join(name), bytes).unwrap();
    }
    files.len()
}

/// At most `max` level plans, their frames cut to `frames` (seeds stay small).
fn trim(plan: &LevelPlan, frames: usize) -> LevelPlan {
    let mut p = plan.clone();
    p.frames.truncate(frames);
    p
}

fn wire_seeds(hier: &Run, fixed: &Run) -> Vec<(String, Vec<u8>)> {
    let mut out: Vec<(String, Vec<u8>)> = Vec::new();
    let mut put = |name: &str, bytes: Vec<u8>| out.push((format!("{name}.bin"), bytes));
    let cams: Vec<CameraInfo> = hier
        .cfg
        .cameras
        .iter()
        .map(|c| CameraInfo {
            name: c.name.clone(),
            width: c.width,
            height: c.height,
            driver: "sim".into(),
        })
        .collect();
    // Agent to coordinator.
    put(
        "agent-join",
        wire::encode(&AgentMessage::Join(Join {
            protocol_version: PROTOCOL_VERSION,
            agent: "agent-0".into(),
            software: common::VERSION.into(),
            cameras: cams,
        })),
    );
    put(
        "agent-clock-ping",
        wire::encode(&AgentMessage::ClockPing {
            seq: 7,
            agent_sent_ns: 1_700_000_000_123_456_789,
        }),
    );
    put(
        "agent-frame-done",
        wire::encode(&AgentMessage::FrameDone(FrameDone {
            frame_id: 12,
            attempt: 1,
            missed: false,
            cameras: vec![CameraExposure {
                camera: 0,
                start_ns: 1_700_000_000_200_000_000,
                end_ns: 1_700_000_000_209_000_000,
                device_timestamps_ns: vec![5_000, 6_000],
                saturated: true,
            }],
        })),
    );
    let levels = |run: &Run, i: usize| -> Vec<CameraLevel> {
        run.summaries[i]
            .iter()
            .enumerate()
            .map(|(c, s)| CameraLevel {
                camera: c as u32,
                summary: s.clone(),
                parts: 1,
                entries: 40 + c as u64,
                calibration: (i == 0).then_some(CameraCalibration {
                    dark_noise_dn: 1.5,
                    noise_floor: 0.02,
                }),
            })
            .collect()
    };
    put(
        "agent-level-done-calibration",
        wire::encode(&AgentMessage::LevelDone {
            level: CALIBRATION_LEVEL,
            cameras: levels(hier, 0),
        }),
    );
    put(
        "agent-level-done",
        wire::encode(&AgentMessage::LevelDone {
            level: 1,
            cameras: levels(hier, 1.min(hier.summaries.len() - 1)),
        }),
    );
    put(
        "agent-watch-projector",
        wire::encode(&AgentMessage::WatchProjector {
            protocol_version: PROTOCOL_VERSION,
            name: "projector-0".into(),
            software: common::VERSION.into(),
        }),
    );
    put(
        "agent-camera-status",
        wire::encode(&AgentMessage::CameraStatus {
            camera: 1,
            available: false,
            detail: "no frame for 2.5 s".into(),
        }),
    );
    // Coordinator to agent.
    put(
        "coord-welcome",
        wire::encode(&CoordinatorMessage::Welcome(Welcome {
            protocol_version: PROTOCOL_VERSION,
            session_id: 0x5eed,
            rig_config: hier.cfg.to_toml(),
            camera_indices: vec![0, 1],
            values: ValueFormat::F16,
        })),
    );
    put(
        "coord-reject",
        wire::encode(&CoordinatorMessage::Reject {
            reason: "agent 'agent-9' is not in the rig config".into(),
        }),
    );
    put(
        "coord-clock-pong",
        wire::encode(&CoordinatorMessage::ClockPong {
            seq: 7,
            agent_sent_ns: 1_700_000_000_123_456_789,
            coordinator_ns: 1_700_000_000_123_999_000,
        }),
    );
    // Real plans: the hierarchical scheme's first and a later level, and the
    // fixed block scan's label-bit and scan-position frames.
    put(
        "coord-level-first",
        wire::encode(&CoordinatorMessage::Level(trim(&hier.plans[0], 8))),
    );
    put(
        "coord-level-last",
        wire::encode(&CoordinatorMessage::Level(trim(
            hier.plans.last().unwrap(),
            8,
        ))),
    );
    put(
        "coord-level-fixed",
        wire::encode(&CoordinatorMessage::Level(trim(&fixed.plans[0], 6))),
    );
    let frame = |kind, pattern| {
        CoordinatorMessage::Frame(FrameSchedule {
            frame_id: 3,
            attempt: 0,
            kind,
            pattern,
            exposures_us: hier.cfg.capture.bracket.exposures_us.clone(),
            gain: 1.0,
            display_start_ns: 1_700_000_000_300_000_000,
            window_ns: 12_000_000,
        })
    };
    put(
        "coord-frame-flood",
        wire::encode(&frame(FrameKind::Flood, Some(Pattern::Flood))),
    );
    put(
        "coord-frame-level",
        wire::encode(&frame(FrameKind::Level { level: 1, index: 2 }, None)),
    );
    put(
        "coord-frame-pattern",
        wire::encode(&frame(
            FrameKind::Dark,
            Some(Pattern::ScanPosition {
                grid: OffsetGrid {
                    block: 8,
                    shift_x: 4,
                    shift_y: 0,
                },
                u: 3,
                v: 5,
            }),
        )),
    );
    put(
        "coord-end-level",
        wire::encode(&CoordinatorMessage::EndLevel {
            level: CALIBRATION_LEVEL,
        }),
    );
    put("coord-finish", wire::encode(&CoordinatorMessage::Finish));
    put(
        "coord-restore",
        wire::encode(&CoordinatorMessage::Restore {
            camera: 0,
            level: 1,
            state: b"opaque pipeline state".to_vec(),
            calibration: b"opaque calibration state".to_vec(),
        }),
    );
    // Column stream headers.
    for (name, content) in [
        (
            "entries",
            ColumnContent::Entries {
                grid: BlockGrid::Quad { level: 3 },
            },
        ),
        ("flood", ColumnContent::Flood),
    ] {
        put(
            &format!("column-header-{name}"),
            wire::encode(&ColumnHeader {
                session_id: 0x5eed,
                camera: 1,
                level: 2,
                content,
                part: 0,
                parts: 2,
                entries: 123,
            }),
        );
    }
    out
}

fn column_seeds(hier: &Run, fixed: &Run) -> Vec<(String, Vec<u8>)> {
    let mut out = Vec::new();
    let p = hier.cfg.projector_size();
    for (scheme, run) in [("hier", hier), ("fixed", fixed)] {
        let t = &run.capture.transport;
        for (c, cam) in t.cameras.iter().enumerate().take(1) {
            let pixels = cam.pixels();
            // A coarse, a middle and the finest level.
            let n = cam.levels.len();
            let mut picks = vec![0, n / 2, n - 1];
            picks.dedup();
            for l in picks {
                let m = &cam.levels[l];
                // The first columns, at most MAX_SEED_ENTRIES entries.
                let mut entries = entries_of(m);
                entries.truncate(MAX_SEED_ENTRIES);
                let blocks = m.grid().id_count(p) as u16;
                for (v, values) in [("f16", ValueFormat::F16), ("f32", ValueFormat::F32)] {
                    let blob = column::encode(
                        &entries,
                        &EncodeOptions {
                            values,
                            zstd_level: 1,
                            quantum: 0.0,
                            mantissa_bits: 10,
                        },
                    );
                    let mut seed = column_prefix(blocks, pixels as u16, entries.len()).to_vec();
                    seed.extend_from_slice(&blob);
                    out.push((format!("{scheme}-cam{c}-level{l}-{v}.bin"), seed));
                }
            }
        }
    }
    // The floodlit image as one column (block 0, every pixel), as agents send it.
    let flood = &hier.capture.flood[0];
    let entries: Vec<TransportEntry> = flood
        .iter()
        .take(MAX_SEED_ENTRIES)
        .enumerate()
        .map(|(pixel, &rgb)| TransportEntry {
            block: 0,
            pixel: pixel as u32,
            rgb,
        })
        .collect();
    let blob = column::encode(&entries, &EncodeOptions::default());
    let mut seed = column_prefix(1, flood.len() as u16, flood.len()).to_vec();
    seed.extend_from_slice(&blob);
    out.push(("flood-f16.bin".into(), seed));
    // An empty blob.
    let mut seed = column_prefix(4, 4, 0).to_vec();
    seed.extend_from_slice(&column::encode(&[], &EncodeOptions::default()));
    out.push(("empty.bin".into(), seed));
    out
}

fn config_seeds(root: &Path, hier: &Run) -> Vec<(String, Vec<u8>)> {
    let mut out = Vec::new();
    let mut paths: Vec<PathBuf> = std::fs::read_dir(root.join("configs"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "toml"))
        .collect();
    paths.sort();
    for p in paths {
        let name = p.file_name().unwrap().to_string_lossy().into_owned();
        out.push((name, std::fs::read(&p).unwrap()));
    }
    // What the coordinator sends agents at join (paths absolute).
    out.push(("welcome-rig.toml".into(), hier.cfg.to_toml().into_bytes()));
    out
}

/// A real store of `run` (every level of camera 0 with its checkpoint, camera
/// 1's calibration, both floodlit images), then seeds of a few of its files each.
fn store_seeds(run: &Run, scratch: &Path) -> Vec<(String, Vec<u8>)> {
    let _ = std::fs::remove_dir_all(scratch);
    let cfg = &run.cfg;
    let cams: Vec<StoredCamera> = cfg
        .views()
        .iter()
        .map(|v| StoredCamera::new(v.name.clone(), v.width, v.height))
        .collect();
    let mut store = Store::create(scratch, cfg.projector_size(), &cams, cfg.to_toml()).unwrap();
    let t = &run.capture.transport;
    let state = b"pipeline state (opaque to the store)".to_vec();
    for (c, cam) in t.cameras.iter().enumerate() {
        store.write_flood(c, &run.capture.flood[c]).unwrap();
        for (l, m) in cam.levels.iter().enumerate() {
            if c == 1 && l > 0 {
                break;
            }
            let level = if l == 0 {
                CALIBRATION_LEVEL
            } else {
                l as u32 - 1
            };
            let summary = &run.summaries[l.min(run.summaries.len() - 1)][c];
            store
                .write_level(c, level, m, Some((summary, &state)))
                .unwrap();
        }
    }
    for (l, plan) in run.plans.iter().enumerate().take(2) {
        store
            .record_progress(LevelProgress {
                level: (l > 0).then(|| l as u32 - 1),
                next_frame_id: 10 * (l as u64 + 1),
                patterns: 4 + l as u64,
                frames: 8 + 2 * l as u64,
                stats: (l > 0).then(|| LevelStats::of(plan, 100, 0.25)),
                last: false,
            })
            .unwrap();
    }
    store.mark_complete().unwrap();
    let manifest = std::fs::read(scratch.join(MANIFEST)).unwrap();
    let file = |rel: &str| (rel.to_string(), std::fs::read(scratch.join(rel)).unwrap());
    let level_files = |dir: &str, checkpoint: bool| {
        let mut f = vec![
            file(&format!("{dir}/indptr.npy")),
            file(&format!("{dir}/indices.npy")),
            file(&format!("{dir}/data.npy")),
        ];
        if checkpoint {
            f.push(file(&format!("{dir}/summary.json")));
            f.push(file(&format!("{dir}/state.bin")));
        }
        f
    };
    // The finer levels hold thousands of entries: the seeds keep to the coarse
    // ones, whose files are a few KB.
    let mut out = vec![
        ("manifest-only.bin".to_string(), join_store(&manifest, &[])),
        (
            "calibration-cam1.bin".into(),
            join_store(&manifest, &level_files("cameras/001/calibration", true)),
        ),
        (
            "flood-cam0.bin".into(),
            join_store(&manifest, &[file("cameras/000/flood.npy")]),
        ),
        (
            "level-00-cam0.bin".into(),
            join_store(&manifest, &level_files("cameras/000/level-00", true)),
        ),
    ];
    // A manifest of one tiny camera whose files are all there: a whole store
    // that reads back (the full stores above name more files than a seed holds).
    let tiny = scratch.join("tiny");
    let p = ProjectorSize::new(4, 4);
    let mut s = Store::create(
        &tiny,
        p,
        &[StoredCamera::new("cam0".into(), 3, 2)],
        String::new(),
    )
    .unwrap();
    let m = LevelMatrix::from_entries(common::acquisition::LevelEntries {
        grid: BlockGrid::Quad { level: 1 },
        entries: vec![
            TransportEntry {
                block: 3,
                pixel: 5,
                rgb: [0.5, 0.25, 1.0],
            },
            TransportEntry {
                block: 0,
                pixel: 1,
                rgb: [2.0, 0.0, 0.125],
            },
        ],
    });
    s.write_level(0, 0, &m, Some((&LevelSummary::default(), b"s")))
        .unwrap();
    s.write_flood(0, &[[1.0, 0.5, 0.25]; 6]).unwrap();
    s.mark_complete().unwrap();
    let tiny_manifest = std::fs::read(tiny.join(MANIFEST)).unwrap();
    let tiny_file = |rel: &str| (rel.to_string(), std::fs::read(tiny.join(rel)).unwrap());
    out.push((
        "tiny-whole.bin".into(),
        join_store(
            &tiny_manifest,
            &[
                tiny_file("cameras/000/flood.npy"),
                tiny_file("cameras/000/level-00/indptr.npy"),
                tiny_file("cameras/000/level-00/indices.npy"),
                tiny_file("cameras/000/level-00/data.npy"),
                tiny_file("cameras/000/level-00/summary.json"),
                tiny_file("cameras/000/level-00/state.bin"),
            ],
        ),
    ));
    std::fs::remove_dir_all(scratch).unwrap();
    out
}

fn main() {
    // One thread: the capture's parallel sums make it differ in the last bits
    // (and so in its plans) from run to run otherwise.
    std::env::set_var("RAYON_NUM_THREADS", "1");
    let root = Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .unwrap()
        .to_path_buf();
    let corpus = std::env::args()
        .nth(1)
        .map(PathBuf::from)
        .unwrap_or_else(|| root.join("fuzz/corpus"));
    let hier = capture(Scheme::from_name("hierarchical").unwrap());
    let fixed = capture(Scheme::from_name("fixed-blocks").unwrap());
    let scratch = std::env::temp_dir().join(format!("dualphoto-seeds-{}", std::process::id()));
    for (target, files) in [
        ("wire", wire_seeds(&hier, &fixed)),
        ("column", column_seeds(&hier, &fixed)),
        ("config", config_seeds(&root, &hier)),
        ("store", store_seeds(&hier, &scratch)),
    ] {
        let n = write_all(&corpus.join(target), &files);
        let bytes: usize = files.iter().map(|(_, b)| b.len()).sum();
        println!("{target}: {n} seeds, {bytes} bytes");
    }
}
