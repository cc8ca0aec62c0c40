//! The agent's processing stage: on a thread of its own, in frame order, it
//! renders simulated cameras' frames, merges each bracket to HDR, runs every
//! camera's pixel tracker and, at the end of a level, encodes the T columns.
//! It runs one frame behind the cameras, so frame f is processed while frame
//! f+1 is exposed.

use crate::camera::Pixels;
use common::acquisition::{LevelEntries, LevelPlan, TransportEntry};
use common::column::{self, EncodeOptions, ValueFormat};
use common::config::RigConfig;
use common::geometry::{BlockGrid, ProjectorSize};
use common::hdr::RawFrame;
use common::pattern::Pattern;
use common::pipeline::CameraPipeline;
use common::sim::{SimCamera, SimScene};
use common::wire::{
    AgentMessage, CameraCalibration, CameraExposure, CameraLevel, ColumnContent, ColumnHeader,
    FrameDone, FrameKind, FrameSchedule, CALIBRATION_LEVEL, MAX_ENTRIES_PER_BLOB,
};
use rayon::prelude::*;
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
    /// A resumed capture: camera `camera` continues from this state.
    Restore {
        camera: u32,
        state: Vec<u8>,
    },
}

/// What the processing stage sends back to the network.
pub enum Outgoing {
    Control(AgentMessage),
    Columns(ColumnHeader, Vec<u8>),
    /// The stage cannot go on.
    Failed(String),
}

struct Camera {
    rig_index: u32,
    pipeline: CameraPipeline,
    sim: Option<SimCamera>,
}

pub struct Processor {
    session_id: u64,
    projector: ProjectorSize,
    values: ValueFormat,
    cameras: Vec<Camera>,
    scene: Option<Arc<SimScene>>,
    plan: Option<LevelPlan>,
    raster: Vec<u8>,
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
        let simulated: Vec<usize> = cameras
            .iter()
            .filter(|c| c.1)
            .map(|c| c.0 as usize)
            .collect();
        let scene = if simulated.is_empty() {
            None
        } else {
            let params = rig.scene_params().subset(&simulated);
            Some(Arc::new(
                SimScene::build(params)
                    .map_err(|e| format!("building the simulated scene: {e}"))?,
            ))
        };
        let mut local = 0;
        let cameras = cameras
            .iter()
            .map(|&(rig_index, sim)| {
                let c = &rig.cameras[rig_index as usize];
                let pixels = c.width as usize * c.height as usize;
                let sim = sim.then(|| {
                    local += 1;
                    SimCamera::for_rig(
                        scene.clone().unwrap(),
                        local - 1,
                        rig_index as usize,
                        rig.sensor.clone(),
                        rig.scene.seed,
                    )
                });
                Camera {
                    rig_index,
                    pipeline: CameraPipeline::new(
                        &rig.capture,
                        projector,
                        pixels,
                        rig.sensor.response(),
                    ),
                    sim,
                }
            })
            .collect();
        Ok(Processor {
            session_id,
            projector,
            values,
            cameras,
            scene,
            plan: None,
            raster: vec![0; projector.pixels()],
        })
    }

    /// Runs until the work channel closes or a step fails.
    pub fn run(mut self, work: mpsc::Receiver<Work>, out: UnboundedSender<Outgoing>) {
        for w in work {
            let r = match w {
                Work::Level(plan) => self.begin_level(plan),
                Work::Frame {
                    schedule,
                    exposures,
                    pixels,
                } => self.frame(schedule, exposures, pixels, &out),
                Work::EndLevel(level) => self.end_level(level, &out),
                Work::Restore { camera, state } => self.restore(camera, &state),
            };
            if let Err(e) = r {
                let _ = out.send(Outgoing::Failed(e));
                return;
            }
        }
    }

    fn restore(&mut self, camera: u32, state: &[u8]) -> Result<(), String> {
        let c = self
            .cameras
            .iter_mut()
            .find(|c| c.rig_index == camera)
            .ok_or_else(|| {
                format!("restore of camera {camera}, which this agent does not drive")
            })?;
        c.pipeline
            .restore(state)
            .map_err(|e| format!("camera {camera}: {e}"))?;
        self.plan = None;
        Ok(())
    }

    fn begin_level(&mut self, plan: LevelPlan) -> Result<(), String> {
        check_plan(&plan, self.projector)?;
        for c in &mut self.cameras {
            c.pipeline.begin_level(&plan)?;
        }
        self.plan = Some(plan);
        Ok(())
    }

    fn frame(
        &mut self,
        schedule: FrameSchedule,
        mut exposures: Vec<CameraExposure>,
        pixels: Vec<Pixels>,
        out: &UnboundedSender<Outgoing>,
    ) -> Result<(), String> {
        let pattern: &Pattern = match schedule.kind {
            FrameKind::Flood | FrameKind::Dark => schedule
                .pattern
                .as_ref()
                .ok_or("a calibration frame without its pattern")?,
            FrameKind::Level { level, index } => {
                let plan = self
                    .plan
                    .as_ref()
                    .filter(|p| p.index == level)
                    .ok_or_else(|| format!("frame of level {level}, whose plan did not come"))?;
                plan.frames.get(index as usize).ok_or_else(|| {
                    format!(
                        "frame {index} of level {level}, which has {} frames",
                        plan.frames.len()
                    )
                })?
            }
        };
        // The light the projector emits, shared by every simulated camera.
        let emitted = match &self.scene {
            Some(scene) => {
                pattern.rasterize(self.projector, &mut self.raster);
                scene.emitted(&self.raster)
            }
            None => Vec::new(),
        };
        let raws: Vec<Vec<RawFrame>> = self
            .cameras
            .par_iter_mut()
            .zip(pixels)
            .map(|(c, px)| match (px, &mut c.sim) {
                (Pixels::Simulated, Some(sim)) => {
                    let radiance = sim.render_emitted(&emitted);
                    Ok(sim.expose_bracket(
                        &radiance,
                        &schedule.exposures_us,
                        schedule.gain,
                        schedule.frame_id,
                    ))
                }
                (Pixels::Simulated, None) => Err("a simulated frame from a real camera".into()),
            })
            .collect::<Result<_, String>>()?;
        let kind = schedule.kind;
        let saturated: Vec<bool> = self
            .cameras
            .par_iter_mut()
            .zip(raws)
            .map(|(c, raw)| -> Result<bool, String> {
                match kind {
                    FrameKind::Flood => Ok(c.pipeline.add_flood(raw)),
                    FrameKind::Dark => {
                        c.pipeline.add_dark(raw);
                        Ok(false)
                    }
                    FrameKind::Level { index, .. } => {
                        let image = c.pipeline.merge(&raw)?;
                        c.pipeline.observe(index as usize, &image)?;
                        Ok(false)
                    }
                }
            })
            .collect::<Result<_, String>>()?;
        for (e, s) in exposures.iter_mut().zip(saturated) {
            e.saturated = s;
        }
        let _ = out.send(Outgoing::Control(AgentMessage::FrameDone(FrameDone {
            frame_id: schedule.frame_id,
            attempt: schedule.attempt,
            missed: false,
            cameras: exposures,
        })));
        Ok(())
    }

    fn end_level(&mut self, level: u32, out: &UnboundedSender<Outgoing>) -> Result<(), String> {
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
                    ValueFormat::F32,
                    out,
                );
            }
            if let Some(LevelEntries { grid, entries: e }) = output.entries {
                parts = self.send_columns(
                    camera,
                    level,
                    ColumnContent::Entries { grid },
                    &e,
                    self.values,
                    out,
                );
                entries = e.len() as u64;
            }
            let state = self
                .cameras
                .iter()
                .find(|c| c.rig_index == camera)
                .expect("own camera")
                .pipeline
                .checkpoint()?;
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
            cameras.push(CameraLevel {
                camera,
                summary: output.summary,
                parts,
                entries,
                calibration,
            });
        }
        let _ = out.send(Outgoing::Control(AgentMessage::LevelDone {
            level,
            cameras,
        }));
        Ok(())
    }

    /// Encodes entries in parts and queues them; returns the number of parts.
    fn send_columns(
        &self,
        camera: u32,
        level: u32,
        content: ColumnContent,
        entries: &[TransportEntry],
        values: ValueFormat,
        out: &UnboundedSender<Outgoing>,
    ) -> u32 {
        let chunks: Vec<&[TransportEntry]> = entries.chunks(MAX_ENTRIES_PER_BLOB / 4).collect();
        let parts = chunks.len() as u32;
        let blobs: Vec<Vec<u8>> = chunks
            .par_iter()
            .map(|c| {
                column::encode(
                    c,
                    &EncodeOptions {
                        values,
                        ..Default::default()
                    },
                )
            })
            .collect();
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

/// A plan from the network must fit the projector before a tracker sees it.
fn check_plan(plan: &LevelPlan, p: ProjectorSize) -> Result<(), String> {
    let ids = plan.grid.id_count(p);
    if let BlockGrid::Quad { level } = plan.grid {
        if level > p.finest_level() {
            return Err(format!(
                "level plan on quad level {level}, the projector's finest is {}",
                p.finest_level()
            ));
        }
    }
    if plan.frames.len() >= u16::MAX as usize {
        return Err(format!("level plan of {} frames", plan.frames.len()));
    }
    for (i, f) in plan.frames.iter().enumerate() {
        if let Pattern::Blocks { grid, ids: blocks } = f {
            if *grid != plan.grid || blocks.iter().any(|&b| b as u64 >= ids) {
                return Err(format!(
                    "frame {i} of the level plan lights blocks outside its grid"
                ));
            }
        }
    }
    Ok(())
}
