//! The agent's processing stage: on a thread of its own, in frame order, it
//! renders simulated cameras' frames, merges each bracket to HDR, runs every
//! camera's pixel tracker and, at the end of a level, encodes the T columns.
//! It runs one frame behind the cameras, so frame f is processed while frame
//! f+1 is exposed.

use crate::camera::Pixels;
use common::acquisition::{LevelEntries, LevelPlan, TransportEntry};
use common::column::{self, EncodeOptions, ValueFormat};
use common::config::RigConfig;
use common::geometry::ProjectorSize;
use common::hdr::RawFrame;
use common::pattern::Pattern;
use common::pipeline::CameraPipeline;
use common::sim::{Light, Rng, SimCamera, SimScene};
use common::wire::{
    AgentMessage, CameraCalibration, CameraExposure, CameraLevel, ColumnContent, ColumnHeader,
    FrameDone, FrameKind, FrameSchedule, CALIBRATION_LEVEL, MAX_ENTRIES_PER_BLOB,
};
use rayon::prelude::*;
use std::collections::HashSet;
use std::sync::mpsc;
use std::sync::Arc;
use tokio::sync::mpsc::UnboundedSender;

/// Work for the processing stage, in order.
pub enum Work {
    Level(LevelPlan),
    Frame {
        schedule: FrameSchedule,
        exposures: Vec<CameraExposure>,
        pixels: Vec<Pixels>,
    },
    EndLevel(u32),
    /// A resumed capture: camera `camera` continues from this state (and
    /// the calibration's, empty when `state` is the calibration's).
    Restore {
        camera: u32,
        state: Vec<u8>,
        calibration: Vec<u8>,
    },
}

/// What the processing stage sends back to the network.
pub enum Outgoing {
    Control(AgentMessage),
    Columns(ColumnHeader, Vec<u8>),
    /// The stage cannot go on.
    Failed(String),
}

/// A stored camera (a whole camera or a sub-view) and its pipeline.
struct Camera {
    rig_index: u32,
    /// Its rectangle of the physical camera's frame: x, y, width, height.
    rect: (u32, u32, u32, u32),
    pipeline: CameraPipeline,
    sim: Option<SimCamera>,
}

pub struct Processor {
    session_id: u64,
    projector: ProjectorSize,
    values: ValueFormat,
    cameras: Vec<Camera>,
    physical: Vec<Physical>,
    scene: Option<Arc<SimScene>>,
    seed: u64,
    plan: Option<LevelPlan>,
    raster: Vec<u8>,
    /// (frame, camera) of the level's frames a camera has used: a frame shown
    /// again (taken again with every exposure after another camera
    /// saturated) is used only by the cameras that did not use it yet.
    used: HashSet<(u64, usize)>,
    /// The level whose results were sent as soon as every camera had used
    /// every frame of it (the coordinator's end of it then asks for nothing).
    ended: Option<u32>,
    /// Frames of a level whose plan has not come yet: the coordinator sends
    /// a level's first frame ahead of its plan (protocol 7), so that the
    /// camera is armed without waiting for the plan's bytes.
    early: Vec<(FrameSchedule, Vec<CameraExposure>, Vec<Pixels>)>,
}

/// Frames of a level kept until its plan comes, at most (a coordinator sends
/// one).
const MAX_EARLY_FRAMES: usize = 8;

/// Pixels a camera decides ahead of its level's end at a time, between
/// frames: a batch holds up a frame that arrives meanwhile by about a
/// millisecond at 64 candidates a pixel (the agent bench's 640x480 level,
/// whose end decides 134,400 such pixels in about 1 s).
const DECIDE_BATCH: usize = 128;

/// A camera this agent drives: one sensor, one or more views (sub-views of a
/// mirror array) that the store keeps as cameras of their own.
struct Physical {
    /// Rig camera index.
    index: u32,
    width: u32,
    height: u32,
    /// Indices into `Processor::cameras`.
    views: Vec<usize>,
    /// One view covering the whole frame.
    whole: bool,
}

impl Processor {
    /// `cameras`: rig camera index of each camera this agent drives, and whether
    /// it is simulated.
    pub fn new(
        session_id: u64,
        rig: &RigConfig,
        cameras: &[(u32, bool)],
        values: ValueFormat,
    ) -> Result<Processor, String> {
        let projector = rig.projector_size();
        let all_views = rig.views();
        // The simulated world holds the views of the simulated cameras.
        let simulated: Vec<usize> = cameras
            .iter()
            .filter(|c| c.1)
            .map(|c| c.0 as usize)
            .collect();
        let sims = rig.simulated_views(&simulated)?;
        let scene = sims.first().map(|c| c[0].1.scene.clone());
        let mut sims = sims.into_iter();
        let mut views = Vec::new();
        let mut physical = Vec::new();
        for &(index, sim) in cameras {
            let c = &rig.cameras[index as usize];
            let mine: Vec<(u32, Option<SimCamera>)> = if sim {
                let s = sims.next().expect("a simulated world per simulated camera");
                s.into_iter().map(|(v, s)| (v, Some(s))).collect()
            } else {
                rig.views_of(index as usize)
                    .into_iter()
                    .map(|v| (v, None))
                    .collect()
            };
            let first = views.len();
            for (v, sim) in mine {
                let view = &all_views[v as usize];
                views.push(Camera {
                    rig_index: v,
                    rect: (view.x, view.y, view.width, view.height),
                    pipeline: CameraPipeline::new(
                        &rig.capture,
                        projector,
                        view.pixels(),
                        rig.sensor.response(),
                    ),
                    sim,
                });
            }
            physical.push(Physical {
                index,
                width: c.width,
                height: c.height,
                views: (first..views.len()).collect(),
                whole: c.subviews.is_none(),
            });
        }
        Ok(Processor {
            session_id,
            projector,
            values,
            cameras: views,
            physical,
            scene,
            seed: rig.scene.seed,
            plan: None,
            used: HashSet::new(),
            ended: None,
            early: Vec::new(),
            raster: vec![0; projector.pixels()],
        })
    }

    /// Runs until the work channel closes or a step fails.
    pub fn run(mut self, work: mpsc::Receiver<Work>, out: UnboundedSender<Outgoing>) {
        loop {
            let w = match work.try_recv() {
                Ok(w) => w,
                Err(mpsc::TryRecvError::Disconnected) => return,
                // Nothing queued: the level's pixels whose frames are all in
                // are decided now, while the cameras expose, rather than all
                // at its end (the end of a level waits for them).
                Err(mpsc::TryRecvError::Empty) if self.decide_ahead() => continue,
                Err(mpsc::TryRecvError::Empty) => match work.recv() {
                    Ok(w) => w,
                    Err(_) => return,
                },
            };
            let r = match w {
                Work::Level(plan) => self.begin_level(plan).and_then(|()| {
                    std::mem::take(&mut self.early)
                        .into_iter()
                        .try_for_each(|(s, e, p)| self.frame(s, e, p, &out))
                }),
                Work::Frame {
                    schedule,
                    exposures,
                    pixels,
                } if self.before_its_plan(&schedule) => {
                    if self.early.len() == MAX_EARLY_FRAMES {
                        Err(format!(
                            "frame {}: more than {MAX_EARLY_FRAMES} frames of a level before its plan ({:?})",
                            schedule.frame_id, schedule.kind
                        ))
                    } else {
                        self.early.push((schedule, exposures, pixels));
                        Ok(())
                    }
                }
                Work::Frame {
                    schedule,
                    exposures,
                    pixels,
                } => self.frame(schedule, exposures, pixels, &out),
                // Sent already, when its last frame was used.
                Work::EndLevel(level) if self.ended == Some(level) => Ok(()),
                Work::EndLevel(level) => self.end_level(level, &out),
                Work::Restore {
                    camera,
                    state,
                    calibration,
                } => self.restore(camera, &state, &calibration),
            };
            if let Err(e) = r {
                let _ = out.send(Outgoing::Failed(e));
                return;
            }
        }
    }

    /// A batch of decisions ahead of the level's end, per camera; whether
    /// more are ready.
    fn decide_ahead(&mut self) -> bool {
        let mut more = false;
        for c in &mut self.cameras {
            // (Before calibration there is nothing to decide.)
            more |= c.pipeline.decide_ready(DECIDE_BATCH).unwrap_or(false);
        }
        more
    }

    /// A frame of a level whose plan is not here yet.
    fn before_its_plan(&self, schedule: &FrameSchedule) -> bool {
        match schedule.kind {
            FrameKind::Level { level, .. } => self.plan.as_ref().is_none_or(|p| p.index < level),
            _ => false,
        }
    }

    fn restore(&mut self, camera: u32, state: &[u8], calibration: &[u8]) -> Result<(), String> {
        let c = self
            .cameras
            .iter_mut()
            .find(|c| c.rig_index == camera)
            .ok_or_else(|| {
                format!("restore of camera {camera}, which this agent does not drive")
            })?;
        c.pipeline
            .restore(state, (!calibration.is_empty()).then_some(calibration))
            .map_err(|e| format!("camera {camera}: {e}"))?;
        self.plan = None;
        self.ended = None;
        Ok(())
    }

    fn begin_level(&mut self, plan: LevelPlan) -> Result<(), String> {
        let t = std::time::Instant::now();
        check_plan(&plan, self.projector)?;
        for c in &mut self.cameras {
            c.pipeline.begin_level(&plan)?;
        }
        tracing::debug!(
            level = plan.index,
            frames = plan.frames.len(),
            s = t.elapsed().as_secs_f64(),
            "level begun"
        );
        self.plan = Some(plan);
        self.used.clear();
        self.ended = None;
        Ok(())
    }

    fn frame(
        &mut self,
        schedule: FrameSchedule,
        mut exposures: Vec<CameraExposure>,
        pixels: Vec<Pixels>,
        out: &UnboundedSender<Outgoing>,
    ) -> Result<(), String> {
        let pattern: &Pattern = schedule.pattern_in(self.plan.as_ref())?;
        // A level's frames were checked with its plan; a calibration frame
        // carries its own pattern, checked here.
        if !matches!(schedule.kind, FrameKind::Level { .. }) {
            pattern
                .check(self.projector)
                .map_err(|e| format!("frame {}: {e}", schedule.frame_id))?;
        }
        // The light the projector emits, shared by every simulated camera.
        let light = self.scene.as_ref().map(|scene| {
            pattern.rasterize(self.projector, &mut self.raster);
            scene.light(&self.raster)
        });
        let raws = self.raw_frames(&schedule, light.as_ref(), pixels)?;
        let kind = schedule.kind;
        let used = &self.used;
        let id = schedule.frame_id;
        let saturated: Vec<bool> = self
            .cameras
            .par_iter_mut()
            .enumerate()
            .zip(raws)
            .map(|((i, c), raw)| -> Result<bool, String> {
                match kind {
                    FrameKind::Flood => Ok(c.pipeline.add_flood(raw)),
                    FrameKind::Dark => {
                        c.pipeline.add_dark(raw);
                        Ok(false)
                    }
                    FrameKind::Level { .. } if used.contains(&(id, i)) => Ok(false),
                    FrameKind::Level { .. } if c.pipeline.needs_shorter(&raw) => Ok(true),
                    FrameKind::Level { index, .. } => {
                        let image = c.pipeline.merge(&raw)?;
                        c.pipeline.observe(index as usize, image)?;
                        Ok(false)
                    }
                }
            })
            .collect::<Result<_, String>>()?;
        if let FrameKind::Level { .. } = kind {
            for (i, s) in saturated.iter().enumerate() {
                if !s {
                    self.used.insert((id, i));
                }
            }
        }
        for (e, s) in exposures.iter_mut().zip(saturated) {
            e.saturated = s;
        }
        let _ = out.send(Outgoing::Control(AgentMessage::FrameDone(FrameDone {
            frame_id: schedule.frame_id,
            attempt: schedule.attempt,
            missed: false,
            cameras: exposures,
        })));
        // Every camera has used every frame of the level (`used` holds one
        // entry per frame and camera, of this level only): nothing more of it
        // can come to this agent (a frame is shown again only to an agent
        // that missed it or saturated in it), so its results go now, while
        // the other agents finish, instead of after the coordinator's end of
        // the level.
        if let (FrameKind::Level { level, .. }, Some(plan)) = (kind, &self.plan) {
            let n = plan.frames.len();
            if self.ended.is_none() && self.used.len() == n * self.cameras.len() {
                self.end_level(level, out)?;
                self.ended = Some(level);
            }
        }
        // Likewise the calibration, once every camera has its dark brackets
        // (the coordinator shows them last, each to an agent until it is
        // used): its end waited for every agent's report of the last one and
        // then for the coordinator's word (at 16 agents the calibration's end
        // took 12.6-15.1 ms against 15.4-17.5, three pairs).
        if kind == FrameKind::Dark
            && self.ended.is_none()
            && self.cameras.iter().all(|c| c.pipeline.darks_in())
        {
            self.end_level(CALIBRATION_LEVEL, out)?;
            self.ended = Some(CALIBRATION_LEVEL);
        }
        Ok(())
    }

    /// Every stored camera's raw bracket of one frame, from its physical camera.
    fn raw_frames(
        &mut self,
        schedule: &FrameSchedule,
        light: Option<&Light>,
        pixels: Vec<Pixels>,
    ) -> Result<Vec<Vec<RawFrame>>, String> {
        let mut raws: Vec<Vec<RawFrame>> = vec![Vec::new(); self.cameras.len()];
        for (ph, px) in self.physical.iter().zip(pixels) {
            let frames = match px {
                Pixels::Raw(frames) => {
                    check_frames(ph, &frames, &schedule.exposures_us)?;
                    frames
                }
                Pixels::Simulated => match light {
                    Some(light) => self.simulate(ph, schedule, light)?,
                    None => {
                        return Err(format!(
                            "camera {}: a simulated frame without a simulated scene",
                            ph.index
                        ))
                    }
                },
            };
            if ph.whole {
                raws[ph.views[0]] = frames;
                continue;
            }
            // A mirror array: the frame is cut back into its views.
            for &v in &ph.views {
                let (x, y, w, h) = self.cameras[v].rect;
                raws[v] = frames
                    .iter()
                    .map(|f| RawFrame {
                        exposure_us: f.exposure_us,
                        gain: f.gain,
                        data: (y..y + h)
                            .flat_map(|row| {
                                let at = (row * ph.width + x) as usize;
                                f.data[at..at + w as usize].iter().copied()
                            })
                            .collect(),
                    })
                    .collect();
            }
        }
        Ok(raws)
    }

    /// A simulated camera's bracket: its view (or, for a mirror array, every
    /// view rendered into its rectangle of one sensor frame) exposed through
    /// the sensor model.
    fn simulate(
        &self,
        ph: &Physical,
        schedule: &FrameSchedule,
        light: &Light,
    ) -> Result<Vec<RawFrame>, String> {
        let first = ph.views[0];
        let Some(sim) = self.cameras[first].sim.as_ref() else {
            return Err(format!(
                "camera {}: a simulated frame from a real camera",
                ph.index
            ));
        };
        if ph.whole {
            let radiance = sim.render_light(light);
            return Ok(sim.expose_bracket(
                &radiance,
                &schedule.exposures_us,
                schedule.gain,
                schedule.frame_id,
            ));
        }
        let sims: Vec<(&SimCamera, common::sim::Rect)> = ph
            .views
            .iter()
            .map(|&v| (self.cameras[v].sim.as_ref().unwrap(), self.cameras[v].rect))
            .collect();
        let full = common::sim::compose_views(&sims, ph.width, ph.height, light);
        Ok(schedule
            .exposures_us
            .iter()
            .enumerate()
            .map(|(k, &t)| {
                let rng = Rng::derive(
                    self.seed,
                    (1 << 32) | ph.index as u64,
                    (schedule.frame_id << 8) | k as u64,
                );
                sim.sensor.expose(&full, t, schedule.gain, rng)
            })
            .collect())
    }

    fn end_level(&mut self, level: u32, out: &UnboundedSender<Outgoing>) -> Result<(), String> {
        let t = std::time::Instant::now();
        let last = level != CALIBRATION_LEVEL
            && self
                .plan
                .as_ref()
                .is_some_and(|p| p.index == level && p.last);
        let mut results = Vec::new();
        for c in &mut self.cameras {
            if level == CALIBRATION_LEVEL {
                let cal = c.pipeline.calibrate()?;
                let flood: Vec<TransportEntry> = cal
                    .flood
                    .iter()
                    .enumerate()
                    .map(|(k, &rgb)| TransportEntry {
                        block: 0,
                        pixel: k as u32,
                        rgb,
                    })
                    .collect();
                let info = CameraCalibration {
                    dark_noise_dn: cal.dark_noise_dn,
                    noise_floor: cal.noise_floor,
                };
                results.push((c.rig_index, cal.output, Some(info), Some(flood)));
            } else {
                match &self.plan {
                    Some(p) if p.index == level => {}
                    _ => {
                        return Err(format!(
                            "end of level {level}, which is not the current one"
                        ))
                    }
                }
                results.push((c.rig_index, c.pipeline.end_level()?, None, None));
            }
        }
        let decided = t.elapsed();
        let mut cameras = Vec::new();
        for (camera, output, calibration, flood) in results {
            let mut parts = 0;
            let mut entries = 0;
            if let Some(flood) = flood {
                self.send_columns(
                    camera,
                    level,
                    ColumnContent::Flood,
                    &flood,
                    EncodeOptions {
                        values: ValueFormat::F32,
                        ..Default::default()
                    },
                    out,
                );
            }
            if let Some(LevelEntries { grid, entries: e }) = output.entries {
                let pipeline = &self
                    .cameras
                    .iter()
                    .find(|c| c.rig_index == camera)
                    .expect("own camera")
                    .pipeline;
                let opts = EncodeOptions {
                    values: self.values,
                    quantum: pipeline.value_quantum(),
                    mantissa_bits: pipeline.value_bits(),
                    ..Default::default()
                };
                parts = self.send_columns(
                    camera,
                    level,
                    ColumnContent::Entries { grid },
                    &e,
                    opts,
                    out,
                );
                entries = e.len() as u64;
            }
            // The state to resume from, except after the capture's last level
            // (none follows it; at 16 agents, a 33 KB checkpoint each that the
            // capture's end waited for, and 16 files more to make durable).
            if !last {
                let state = self
                    .cameras
                    .iter()
                    .find(|c| c.rig_index == camera)
                    .expect("own camera")
                    .pipeline
                    .checkpoint(level == CALIBRATION_LEVEL)?;
                let _ = out.send(Outgoing::Columns(
                    ColumnHeader {
                        session_id: self.session_id,
                        camera,
                        level,
                        content: ColumnContent::State,
                        part: 0,
                        parts: 1,
                        entries: 0,
                    },
                    state,
                ));
            }
            if level == CALIBRATION_LEVEL {
                tracing::info!(camera, "calibration captured");
            } else {
                tracing::info!(
                    level,
                    camera,
                    entries,
                    subdivide = output.summary.subdivided.len(),
                    "level captured"
                );
            }
            cameras.push(CameraLevel {
                camera,
                summary: output.summary,
                parts,
                entries,
                calibration,
            });
        }
        tracing::debug!(
            level,
            s = t.elapsed().as_secs_f64(),
            decide_s = decided.as_secs_f64(),
            "level ended (decide_s: the trackers' decisions, the rest encoding and checkpoints)"
        );
        let _ = out.send(Outgoing::Control(AgentMessage::LevelDone {
            level,
            cameras,
        }));
        Ok(())
    }

    /// Encodes entries in parts (values rounded as `opts` says) and queues
    /// them; returns the number of parts.
    fn send_columns(
        &self,
        camera: u32,
        level: u32,
        content: ColumnContent,
        entries: &[TransportEntry],
        opts: EncodeOptions,
        out: &UnboundedSender<Outgoing>,
    ) -> u32 {
        let chunks: Vec<&[TransportEntry]> = entries.chunks(MAX_ENTRIES_PER_BLOB / 4).collect();
        let parts = chunks.len() as u32;
        // One part (every level of a small camera) is encoded here: handed to
        // a rayon thread, the last level's 6,034 entries of the orchestration
        // bench's camera took 2.1 ms, waking a pool thread that then made its
        // own zstd contexts; here 1.0-1.3 ms, this thread's contexts kept.
        let blobs: Vec<Vec<u8>> = if chunks.len() == 1 {
            vec![column::encode(chunks[0], &opts)]
        } else {
            chunks
                .par_iter()
                .map(|c| column::encode(c, &opts))
                .collect()
        };
        for (part, (blob, c)) in blobs.into_iter().zip(&chunks).enumerate() {
            let header = ColumnHeader {
                session_id: self.session_id,
                camera,
                level,
                content,
                part: part as u32,
                parts,
                entries: c.len() as u64,
            };
            let _ = out.send(Outgoing::Columns(header, blob));
        }
        parts
    }
}

/// A device's bracket must be whole and the camera's size before it is used.
fn check_frames(ph: &Physical, frames: &[RawFrame], exposures_us: &[u32]) -> Result<(), String> {
    let pixels = (ph.width * ph.height) as usize;
    if frames.len() != exposures_us.len() {
        return Err(format!(
            "camera {}: {} frames for a bracket of {}",
            ph.index,
            frames.len(),
            exposures_us.len()
        ));
    }
    for f in frames {
        if f.data.len() < pixels {
            return Err(format!(
                "camera {}: a frame of {} pixels, {} expected",
                ph.index,
                f.data.len(),
                pixels
            ));
        }
    }
    Ok(())
}

/// A plan from the network must fit the projector before a tracker sees it.
fn check_plan(plan: &LevelPlan, p: ProjectorSize) -> Result<(), String> {
    plan.grid
        .check(p)
        .map_err(|e| format!("level plan on grid {:?}: {e}", plan.grid))?;
    if plan.frames.len() >= u16::MAX as usize {
        return Err(format!("level plan of {} frames", plan.frames.len()));
    }
    for (i, f) in plan.frames.iter().enumerate() {
        let other_grid = matches!(f, Pattern::Blocks { grid, .. } if *grid != plan.grid);
        if other_grid || f.check(p).is_err() {
            return Err(format!(
                "frame {i} of the level plan lights blocks outside its grid"
            ));
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use common::wire::FrameKind;

    fn level_frame(level: u32, index: u32) -> Work {
        Work::Frame {
            schedule: FrameSchedule {
                frame_id: 100 + index as u64,
                attempt: 0,
                kind: FrameKind::Level { level, index },
                pattern: None,
                exposures_us: vec![1000],
                gain: 1.0,
                display_start_ns: 0,
                window_ns: 2_000_000,
            },
            exposures: Vec::new(),
            pixels: vec![Pixels::Simulated],
        }
    }

    /// What the processing stage sends for `work`, in order.
    fn run(work: Vec<Work>) -> Vec<Outgoing> {
        let rig = RigConfig::demo();
        let p = Processor::new(1, &rig, &[(0, true)], ValueFormat::F16).unwrap();
        let (tx, rx) = mpsc::channel();
        for w in work {
            tx.send(w).unwrap();
        }
        drop(tx);
        let (out, mut got) = tokio::sync::mpsc::unbounded_channel();
        p.run(rx, out);
        std::iter::from_fn(|| got.try_recv().ok()).collect()
    }

    fn calibration_frame(kind: FrameKind, frame_id: u64, exposures: &[u32]) -> Work {
        let pattern = match kind {
            FrameKind::Flood => Pattern::Flood,
            _ => Pattern::Dark,
        };
        Work::Frame {
            schedule: FrameSchedule {
                frame_id,
                attempt: 0,
                kind,
                pattern: Some(pattern),
                exposures_us: exposures.to_vec(),
                gain: 1.0,
                display_start_ns: 0,
                window_ns: 50_000_000,
            },
            exposures: Vec::new(),
            pixels: vec![Pixels::Simulated],
        }
    }

    #[test]
    fn the_calibration_ends_by_itself_with_its_last_dark_bracket() {
        let rig = RigConfig::demo();
        let bracket = rig.capture.bracket.exposures_us.clone();
        let repeats = rig.capture.dark_repeats as u64;
        assert!(repeats >= 2, "the demo rig takes {repeats} dark brackets");
        let work = |darks: u64| -> Vec<Work> {
            std::iter::once(calibration_frame(FrameKind::Flood, 0, &bracket))
                .chain((1..=darks).map(|i| calibration_frame(FrameKind::Dark, i, &bracket)))
                .collect()
        };
        let ended = |out: &[Outgoing]| {
            out.iter()
                .filter(|o| {
                    matches!(
                        o,
                        Outgoing::Control(AgentMessage::LevelDone {
                            level: CALIBRATION_LEVEL,
                            ..
                        })
                    )
                })
                .count()
        };
        let sent = |out: &[Outgoing], content: ColumnContent| {
            out.iter()
                .filter(|o| matches!(o, Outgoing::Columns(h, _) if h.content == content))
                .count()
        };
        // A dark bracket short: the frames' reports alone.
        let out = run(work(repeats - 1));
        assert_eq!(ended(&out), 0);
        assert_eq!(sent(&out, ColumnContent::Flood), 0);
        // The last one ends it: the floodlit image, the state and the report.
        let out = run(work(repeats));
        assert_eq!(ended(&out), 1);
        assert_eq!(sent(&out, ColumnContent::Flood), 1);
        assert_eq!(sent(&out, ColumnContent::State), 1);
        assert!(!out.iter().any(|o| matches!(o, Outgoing::Failed(_))));
        // Once: the coordinator's end of it, after them, asks for nothing.
        let mut w = work(repeats);
        w.push(Work::EndLevel(CALIBRATION_LEVEL));
        assert_eq!(ended(&run(w)), 1);
        // The same calibration ended by the coordinator sends the same.
        let mut w = work(repeats - 1);
        w.push(Work::EndLevel(CALIBRATION_LEVEL));
        let by_word = run(w);
        assert_eq!(ended(&by_word), 1);
        assert_eq!(sent(&by_word, ColumnContent::Flood), 1);
    }

    #[test]
    fn frames_ahead_of_their_plan_wait_for_it_up_to_a_bound() {
        // A level's first frames before its plan: kept, nothing sent.
        let early: Vec<Work> = (0..MAX_EARLY_FRAMES as u32)
            .map(|i| level_frame(0, i))
            .collect();
        assert!(run(early).is_empty());
        // One more and the stage stops, naming why.
        let early: Vec<Work> = (0..=MAX_EARLY_FRAMES as u32)
            .map(|i| level_frame(0, i))
            .collect();
        match run(early).as_slice() {
            [Outgoing::Failed(e)] => assert!(
                e.contains("frame 108: more than 8 frames of a level before its plan"),
                "{e}"
            ),
            other => panic!("{} messages", other.len()),
        }
    }
}
