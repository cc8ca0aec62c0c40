//! What happens to one camera's (or sub-view's) frames, in the same order on a
//! node agent and in the in-process capture: floodlit and dark calibration
//! brackets, the dark reference and noise floor, the HDR merge of every level
//! frame, and the pixel tracker that turns merged images into T entries.
//!
//! Sans-IO: frames go in, T entries and level summaries come out. Never reads a
//! clock, never blocks, never talks to a camera.

use crate::acquisition::{LevelOutput, LevelPlan, NoiseFloor, PixelTracker, Rgb};
use crate::capture::{CaptureSettings, ResponseMode};
use crate::geometry::ProjectorSize;
use crate::hdr::{
    merge_into, recover_response, saturates, DarkReference, MergeParams, RawFrame, SensorResponse,
};
use serde::{Deserialize, Serialize};

/// Figures of a camera's calibration.
#[derive(Clone, Debug, PartialEq)]
pub struct Calibration {
    /// Temporal noise of one dark sample, DN.
    pub dark_noise_dn: f32,
    /// The HDR noise floor, radiometric units, of the quietest pixel (the
    /// one the projector's black reaches least): one number for the camera,
    /// which T values are rounded against.
    pub noise_floor: f32,
    /// Each pixel's own floor, which the tracker holds it to
    /// ([`DarkReference::pixel_floors`]).
    pub pixel_floors: Vec<f32>,
    /// The merged floodlit image.
    pub flood: Vec<Rgb>,
    /// The tracker's output for the floodlit frame (the root level).
    pub output: LevelOutput,
}

/// What a pipeline keeps between levels: enough to resume a capture.
///
/// The calibration's part (the response, the dark reference: an f32 per
/// pixel, channel and exposure, 22 MB for a 640x480 camera at six exposures;
/// the merge parameters) does not change after calibration, so only the
/// calibration's checkpoint carries it. A level's checkpoint carries the
/// tracker and the calibration's fingerprint, and is restored together with
/// the calibration's ([`CameraPipeline::restore`]).
#[derive(Serialize, Deserialize)]
struct Checkpoint {
    version: u32,
    pixels: u64,
    /// [`fingerprint`] of the calibration this state continues.
    calibration_id: u64,
    /// In the calibration's checkpoint only.
    calibration: Option<Calibrated>,
    #[serde(with = "crate::wire::bytes")]
    tracker: Vec<u8>,
}

/// What calibration fixes for the rest of a capture.
#[derive(Clone, Serialize, Deserialize)]
struct Calibrated {
    response: SensorResponse,
    dark: DarkReference,
    params: MergeParams,
}

const CHECKPOINT_VERSION: u32 = 5;

/// Logs how far the projector's black lifts pixels' noise floors above the
/// lowest (a pixel it barely reaches): a rig whose long exposures saturate
/// on the black alone measures its weak light poorly.
fn log_floors(floors: &[f32], dark: &DarkReference) {
    if floors.is_empty() {
        return;
    }
    let mut sorted = floors.to_vec();
    sorted.sort_unstable_by(f32::total_cmp);
    let at = |q: f64| sorted[((sorted.len() - 1) as f64 * q) as usize];
    let lifted = floors.iter().filter(|&&f| f > 4.0 * sorted[0]).count();
    tracing::info!(
        min = at(0.0),
        median = at(0.5),
        p99 = at(0.99),
        max = at(1.0),
        offset_dn2 = dark.noise.offset_dn2,
        per_dn = dark.noise.per_dn,
        "noise floor per pixel: {lifted} of {} pixels above 4x the lowest",
        floors.len()
    );
}

/// A 64-bit fingerprint of a calibration's encoding, to tell one camera's or
/// capture's from another's (not cryptographic): FNV-1a over 8-byte words.
fn fingerprint(bytes: &[u8]) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325 ^ bytes.len() as u64;
    let mut words = bytes.chunks_exact(8);
    for w in &mut words {
        h = (h ^ u64::from_le_bytes(w.try_into().expect("8 bytes"))).wrapping_mul(0x100_0000_01b3);
    }
    for &b in words.remainder() {
        h = (h ^ b as u64).wrapping_mul(0x100_0000_01b3);
    }
    h
}

/// One camera's frame pipeline.
pub struct CameraPipeline {
    settings: CaptureSettings,
    projector: ProjectorSize,
    pixels: usize,
    response: SensorResponse,
    flood_raw: Vec<RawFrame>,
    darks: Vec<Vec<RawFrame>>,
    dark: Option<DarkReference>,
    params: MergeParams,
    tracker: Option<Box<dyn PixelTracker>>,
    /// [`fingerprint`] of the calibration (0 before it).
    calibration_id: u64,
    /// The capture's merges so far (logged at debug level as levels end).
    merges: Merges,
    /// One sigma of the quietest pixel's noise floor (radiometric units; 0
    /// before calibration): what T values are rounded against.
    quietest_sigma: f32,
}

/// The lowest of `floors` (0 for none).
fn lowest(floors: &[f32]) -> f32 {
    floors.iter().copied().reduce(f32::min).unwrap_or(0.0)
}

/// Merges into fresh memory and into buffers the tracker handed back.
#[derive(Clone, Copy, Debug, Default)]
struct Merges {
    fresh: usize,
    reused: usize,
}

impl CameraPipeline {
    /// A pipeline for a camera of `pixels` pixels whose nominal response is `response`.
    pub fn new(
        settings: &CaptureSettings,
        projector: ProjectorSize,
        pixels: usize,
        response: SensorResponse,
    ) -> Self {
        CameraPipeline {
            settings: settings.clone(),
            projector,
            pixels,
            response,
            flood_raw: Vec::new(),
            darks: Vec::new(),
            dark: None,
            params: MergeParams {
                headroom_dn: settings.headroom_dn,
            },
            tracker: None,
            calibration_id: 0,
            merges: Merges::default(),
            quietest_sigma: 0.0,
        }
    }

    pub fn pixels(&self) -> usize {
        self.pixels
    }

    /// Adds floodlit exposures (kept sorted by exposure time). Returns whether
    /// the shortest exposure of these frames saturates somewhere, in which case
    /// the capture adds shorter ones (`capture::shorter_floods`).
    pub fn add_flood(&mut self, frames: Vec<RawFrame>) -> bool {
        // This bracket's shortest exposure (frames arrive in any order
        // where one was taken again).
        let saturated = frames
            .iter()
            .min_by_key(|f| f.exposure_us)
            .is_some_and(|f| saturates(f, &self.response, &self.params));
        self.flood_raw.extend(frames);
        self.flood_raw.sort_by_key(|f| f.exposure_us);
        saturated
    }

    /// The exposures the floodlit frame was taken at; the dark frames repeat them.
    pub fn flood_exposures(&self) -> Vec<u32> {
        self.flood_raw.iter().map(|f| f.exposure_us).collect()
    }

    /// Adds one dark bracket (taken at [`Self::flood_exposures`]).
    pub fn add_dark(&mut self, frames: Vec<RawFrame>) {
        self.darks.push(frames);
    }

    /// Whether the calibration's dark brackets (`dark_repeats` of them, the
    /// last frames it shows) are all in: it can be ended.
    pub fn darks_in(&self) -> bool {
        self.darks.len() >= self.settings.dark_repeats as usize
    }

    /// Has the tracker combine each level with the one before it, unless the
    /// settings say not to or the sensor is not linear: the
    /// variance model ([`crate::hdr::MeasurementNoise`]) is a linear sensor's,
    /// and a recovered response's scale error differs between a block read
    /// near the top of the curve and its children read lower, so the levels
    /// of such a sensor are not combined.
    fn combine_levels_in(
        &self,
        tracker: &mut dyn PixelTracker,
        dark: &DarkReference,
        params: &MergeParams,
    ) {
        if self.settings.combine_levels && self.settings.response == ResponseMode::Linear {
            tracker.set_measurement_noise(dark.measurement_noise(
                self.settings.bracket.gain,
                &self.response,
                params,
            ));
        }
    }

    /// Builds the dark reference, merges the floodlit bracket and calibrates the tracker.
    pub fn calibrate(&mut self) -> Result<Calibration, String> {
        if self.flood_raw.is_empty() || self.darks.is_empty() {
            return Err(format!(
                "calibration needs floodlit and dark frames ({} floodlit, {} dark brackets)",
                self.flood_raw.len(),
                self.darks.len()
            ));
        }
        // A floodlit step the capture did not need (shown with the one
        // before it, `capture::shorter_floods`) is shorter than every dark
        // exposure: dropped.
        let darkest = self.darks.iter().flatten().map(|f| f.exposure_us).min();
        if let Some(shortest) = darkest {
            self.flood_raw.retain(|f| f.exposure_us >= shortest);
        }
        if self.flood_raw.is_empty() {
            return Err(format!(
                "calibration: the dark frames' shortest exposure, {darkest:?} us, is longer than every floodlit one"
            ));
        }
        let exposures = self.flood_exposures();
        for (r, d) in self.darks.iter().enumerate() {
            let e: Vec<u32> = d.iter().map(|f| f.exposure_us).collect();
            if e != exposures {
                return Err(format!(
                    "dark bracket {r} has exposures {e:?}, the floodlit frame {exposures:?}"
                ));
            }
        }
        if let Some(f) = self
            .flood_raw
            .iter()
            .chain(self.darks.iter().flatten())
            .find(|f| f.data.len() != self.pixels)
        {
            return Err(format!(
                "a calibration frame has {} pixels, the camera {}",
                f.data.len(),
                self.pixels
            ));
        }
        if self.settings.response == ResponseMode::Recover {
            // The black level: the median dark value at the shortest exposure.
            let mut d: Vec<u16> = self.darks[0][0].data.iter().map(|v| v[1]).collect();
            d.sort_unstable();
            let black = d[d.len() / 2] as f32;
            self.response.linearise =
                recover_response(&self.flood_raw, self.response.max_dn, black, 150, 20.0);
        }
        let dark = DarkReference::from_frames(&self.darks, &self.response);
        let floors = dark.pixel_floors(
            self.settings.noise_sigmas,
            self.settings.bracket.gain,
            &self.response,
            &self.params,
        );
        log_floors(&floors, &dark);
        let noise_floor = lowest(&floors);
        self.quietest_sigma = noise_floor / self.settings.noise_sigmas;
        let dark_noise_dn = dark.noise_dn;
        self.dark = Some(dark);
        let flood_raw = std::mem::take(&mut self.flood_raw);
        let flood = self.merge(&flood_raw);
        self.flood_raw = flood_raw;
        let flood = flood?;
        let mut tracker = self.settings.scheme.tracker(
            self.projector,
            self.pixels,
            NoiseFloor::PerPixel(floors.clone()),
        );
        self.combine_levels_in(
            tracker.as_mut(),
            self.dark.as_ref().expect("just built"),
            &self.params,
        );
        let mut output = tracker.calibrate(&flood);
        output.summary.ceilings = self.dark.as_ref().expect("just built").ceilings(
            self.settings.bracket.gain,
            &self.response,
            &self.params,
        );
        self.tracker = Some(tracker);
        self.flood_raw.clear();
        self.darks.clear();
        let calibrated = self.calibrated().expect("just calibrated");
        self.calibration_id =
            fingerprint(&postcard::to_allocvec(&calibrated).expect("calibration serialises"));
        Ok(Calibration {
            dark_noise_dn,
            noise_floor,
            pixel_floors: floors,
            flood,
            output,
        })
    }

    /// Merges one bracket into an HDR image (after calibration), into a
    /// buffer the tracker has done with where it has one (fresh memory
    /// costs a page fault per 4 KiB; a capture takes it for its first few
    /// frames only, until its tracker has buffers to hand back).
    pub fn merge(&mut self, frames: &[RawFrame]) -> Result<Vec<Rgb>, String> {
        let dark = self.dark.as_ref().ok_or("merge before calibration")?;
        if let Some(f) = frames
            .iter()
            .find(|f| f.data.len() != self.pixels || !dark.exposures_us.contains(&f.exposure_us))
        {
            return Err(format!(
                "a frame of {} pixels at {} us, the camera has {} pixels and dark frames at {:?} us",
                f.data.len(),
                f.exposure_us,
                self.pixels,
                dark.exposures_us
            ));
        }
        let mut out = match self.tracker.as_mut().and_then(|t| t.spare_image()) {
            Some(buffer) if buffer.len() == self.pixels => {
                self.merges.reused += 1;
                buffer
            }
            _ => {
                self.merges.fresh += 1;
                vec![[0.0; 3]; self.pixels]
            }
        };
        merge_into(frames, dark, &self.response, &self.params, &mut out);
        Ok(out)
    }

    /// Whether a level frame taken at `frames` must be taken again with every
    /// calibrated exposure: its shortest exposure saturates somewhere and a
    /// shorter one was calibrated (the bracket planner predicted the frame
    /// dimmer than it is). With the shortest calibrated exposure a frame is
    /// used as it is: the floodlit frame, the brightest, did not saturate there.
    pub fn needs_shorter(&self, frames: &[RawFrame]) -> bool {
        let (Some(dark), Some(first)) = (&self.dark, frames.iter().min_by_key(|f| f.exposure_us))
        else {
            return false;
        };
        dark.exposures_us
            .first()
            .is_some_and(|&e| e < first.exposure_us)
            && saturates(first, &self.response, &self.params)
    }

    /// The step the camera's T values may be rounded to when they are sent
    /// (`quantise_sigmas` sigmas of the quietest pixel's noise, radiometric
    /// units; 0 before calibration or when off): every stored value is above
    /// its pixel's floor, so the rounding is at most `quantise_sigmas / 2 /
    /// noise_sigmas` of any stored value.
    pub fn value_quantum(&self) -> f32 {
        self.settings.quantise_sigmas * self.quietest_sigma
    }

    /// The f16 mantissa bits the camera's T values keep when they are sent.
    pub fn value_bits(&self) -> u8 {
        self.settings.value_bits
    }

    fn tracker(&mut self) -> Result<&mut Box<dyn PixelTracker>, String> {
        self.tracker
            .as_mut()
            .ok_or_else(|| "level before calibration".to_string())
    }

    pub fn begin_level(&mut self, plan: &LevelPlan) -> Result<(), String> {
        self.tracker()?.begin_level(plan);
        Ok(())
    }

    /// The tracker's view of frame `frame`'s HDR image.
    pub fn observe(&mut self, frame: usize, image: Vec<Rgb>) -> Result<(), String> {
        self.tracker()?.observe(frame, image);
        Ok(())
    }

    /// See [`PixelTracker::decide_ready`].
    pub fn decide_ready(&mut self, max_pixels: usize) -> Result<bool, String> {
        Ok(self.tracker()?.decide_ready(max_pixels))
    }

    pub fn end_level(&mut self) -> Result<LevelOutput, String> {
        let Merges { fresh, reused } = self.merges;
        tracing::debug!(
            fresh,
            reused,
            "merges so far (into fresh memory, into buffers used before)"
        );
        Ok(self.tracker()?.end_level())
    }

    fn calibrated(&self) -> Option<Calibrated> {
        Some(Calibrated {
            response: self.response.clone(),
            dark: self.dark.clone()?,
            params: self.params,
        })
    }

    /// The pipeline's state after calibration or a level (opaque bytes).
    /// `with_calibration`: the calibration's checkpoint, which carries what
    /// calibration fixed (the dark reference above all); the levels' do not,
    /// and are restored with it.
    pub fn checkpoint(&self, with_calibration: bool) -> Result<Vec<u8>, String> {
        let (Some(_), Some(tracker)) = (&self.dark, &self.tracker) else {
            return Err("checkpoint before calibration".into());
        };
        let c = Checkpoint {
            version: CHECKPOINT_VERSION,
            pixels: self.pixels as u64,
            calibration_id: self.calibration_id,
            calibration: if with_calibration {
                self.calibrated()
            } else {
                None
            },
            tracker: tracker.save_state(),
        };
        Ok(postcard::to_allocvec(&c).expect("checkpoint serialises"))
    }

    /// Restores a [`Self::checkpoint`] of a pipeline of the same camera and
    /// settings: `state`, a level's (or the calibration's), and `calibration`,
    /// the calibration's checkpoint of the same capture when `state` does not
    /// carry the calibration itself.
    pub fn restore(&mut self, state: &[u8], calibration: Option<&[u8]>) -> Result<(), String> {
        let parse = |bytes: &[u8], what: &str| -> Result<Checkpoint, String> {
            let c: Checkpoint = postcard::from_bytes(bytes)
                .map_err(|e| format!("pipeline checkpoint ({what}): {e}"))?;
            if c.version != CHECKPOINT_VERSION || c.pixels != self.pixels as u64 {
                return Err(format!(
                    "pipeline checkpoint ({what}) version {} of {} pixels, this camera has {} (version {CHECKPOINT_VERSION})",
                    c.version, c.pixels, self.pixels
                ));
            }
            Ok(c)
        };
        let c = parse(state, "level")?;
        let calibrated = match (c.calibration, calibration) {
            (Some(cal), _) => cal,
            (None, None) => {
                return Err(
                    "pipeline checkpoint of a level without the calibration's checkpoint".into(),
                )
            }
            (None, Some(bytes)) => {
                let cal = parse(bytes, "calibration")?;
                if cal.calibration_id != c.calibration_id {
                    return Err(format!(
                        "pipeline checkpoint of a level continues calibration {:016x}, the calibration's checkpoint is {:016x}",
                        c.calibration_id, cal.calibration_id
                    ));
                }
                cal.calibration
                    .ok_or("the calibration's pipeline checkpoint does not carry the calibration")?
            }
        };
        let mut tracker = self
            .settings
            .scheme
            .tracker(self.projector, self.pixels, 0.0);
        tracker.load_state(&c.tracker)?;
        self.response = calibrated.response;
        self.combine_levels_in(tracker.as_mut(), &calibrated.dark, &calibrated.params);
        // As calibration derives it: the floor a pixel is held to depends on
        // `noise_sigmas` (the exposure it is taken at does), not only its scale.
        let sigmas = self.settings.noise_sigmas;
        self.quietest_sigma = lowest(&calibrated.dark.pixel_floors(
            sigmas,
            self.settings.bracket.gain,
            &self.response,
            &calibrated.params,
        )) / sigmas;
        self.dark = Some(calibrated.dark);
        self.params = calibrated.params;
        self.tracker = Some(tracker);
        self.calibration_id = c.calibration_id;
        self.flood_raw.clear();
        self.darks.clear();
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::RigConfig;
    use crate::pattern::Pattern;
    use crate::sim::{SimCamera, SimScene};
    use std::sync::Arc;

    /// A simulated camera and its pipeline, frames numbered as shown.
    struct Rig {
        cam: SimCamera,
        settings: CaptureSettings,
        projector: ProjectorSize,
        frame: u64,
    }

    impl Rig {
        fn new(seed: u64) -> Rig {
            let mut cfg = RigConfig::demo();
            cfg.projector.width = 16;
            cfg.projector.height = 12;
            cfg.set_cameras(1, 8, 6);
            let scene = Arc::new(SimScene::build(cfg.scene_params()).unwrap());
            Rig {
                cam: SimCamera::for_rig(scene.clone(), 0, 0, cfg.sensor.clone(), seed),
                settings: cfg.capture.clone(),
                projector: scene.projector(),
                frame: 0,
            }
        }

        fn pipeline(&self) -> CameraPipeline {
            let pixels = (self.cam.width() * self.cam.height()) as usize;
            CameraPipeline::new(
                &self.settings,
                self.projector,
                pixels,
                self.cam.sensor.response(),
            )
        }

        fn shoot(&mut self, pattern: &Pattern, exposures: &[u32]) -> Vec<RawFrame> {
            let mut raster = vec![0u8; self.projector.pixels()];
            pattern.rasterize(self.projector, &mut raster);
            let radiance = self.cam.render(&raster);
            self.frame += 1;
            self.cam
                .expose_bracket(&radiance, exposures, self.settings.bracket.gain, self.frame)
        }

        /// A calibrated pipeline and its calibration's summary.
        fn calibrated(&mut self) -> (CameraPipeline, LevelOutput) {
            let mut pl = self.pipeline();
            let mut exposures = self.settings.bracket.exposures_us.clone();
            while pl.add_flood(self.shoot(&Pattern::Flood, &exposures)) {
                exposures = vec![(pl.flood_exposures()[0] / 4).max(1)];
            }
            let dark = pl.flood_exposures();
            for _ in 0..self.settings.dark_repeats.max(2) {
                pl.add_dark(self.shoot(&Pattern::Dark, &dark));
            }
            let cal = pl.calibrate().unwrap();
            (pl, cal.output)
        }

        /// Shows `plan` to every pipeline, each frame the same exposures.
        fn level(&mut self, plan: &LevelPlan, pls: &mut [&mut CameraPipeline]) -> Vec<LevelOutput> {
            let ladder = self.settings.bracket.exposures_us.clone();
            for pl in pls.iter_mut() {
                pl.begin_level(plan).unwrap();
            }
            for (f, pattern) in plan.frames.iter().enumerate() {
                let shot = self.shoot(pattern, &ladder);
                for pl in pls.iter_mut() {
                    let image = pl.merge(&shot).unwrap();
                    pl.observe(f, image).unwrap();
                }
            }
            pls.iter_mut().map(|pl| pl.end_level().unwrap()).collect()
        }
    }

    /// A floodlit step shorter than every dark exposure (one the capture
    /// did not need) is dropped, and the calibration is the one without it;
    /// darks missing a longer floodlit exposure are still refused.
    #[test]
    fn a_floodlit_step_the_darks_leave_out_is_dropped() {
        let mut rig = Rig::new(3);
        let bracket = rig.settings.bracket.exposures_us.clone();
        let shorter = vec![(bracket[0] / 4).max(1)];
        let calibrate = |rig: &mut Rig, floods: &[&[u32]], dark: &[u32]| {
            let mut pl = rig.pipeline();
            for e in floods {
                pl.add_flood(rig.shoot(&Pattern::Flood, e));
            }
            for _ in 0..2 {
                pl.add_dark(rig.shoot(&Pattern::Dark, dark));
            }
            pl.calibrate()
                .map(|c| (c.flood, pl.dark.unwrap().exposures_us))
        };
        let (with_step, exposures) = calibrate(&mut rig, &[&bracket, &shorter], &bracket).unwrap();
        assert_eq!(exposures, bracket);
        // The same frames (noise follows the frame number) without the step.
        rig.frame = 0;
        let plain = {
            let mut pl = rig.pipeline();
            pl.add_flood(rig.shoot(&Pattern::Flood, &bracket));
            rig.frame += 1; // the step's frame number
            for _ in 0..2 {
                pl.add_dark(rig.shoot(&Pattern::Dark, &bracket));
            }
            pl.calibrate().unwrap().flood
        };
        assert_eq!(with_step, plain);
        let e = calibrate(&mut rig, &[&bracket], &bracket[..1]).unwrap_err();
        assert!(e.contains("dark bracket 0 has exposures"), "{e}");
    }

    #[test]
    fn a_levels_checkpoint_leaves_the_dark_reference_to_the_calibrations() {
        let mut rig = Rig::new(1);
        let (mut a, cal) = rig.calibrated();
        let calibration = a.checkpoint(true).unwrap();
        let mut planner = rig.settings.planner(rig.projector);
        let plan = planner.next_level(&[cal.summary]).unwrap();
        let out = rig.level(&plan, &mut [&mut a]).pop().unwrap();
        let state = a.checkpoint(false).unwrap();

        // What a level's checkpoint leaves out is at least the dark reference:
        // an f32 per pixel, channel and calibrated exposure.
        let exposures = a.dark.as_ref().unwrap().exposures_us.len();
        assert!(exposures >= rig.settings.bracket.exposures_us.len());
        let dark_bytes = a.pixels() * 3 * 4 * exposures;
        let with = a.checkpoint(true).unwrap();
        assert!(
            with.len() >= state.len() + dark_bytes,
            "{} bytes with the calibration, {} without, dark reference {dark_bytes}",
            with.len(),
            state.len()
        );

        // Without the calibration's checkpoint a level's cannot be restored.
        let mut b = rig.pipeline();
        let e = b.restore(&state, None).unwrap_err();
        assert!(e.contains("without the calibration"), "{e}");
        // With another capture's calibration (other noise, other dark
        // reference) it is refused, naming both fingerprints.
        let (other, _) = Rig::new(2).calibrated();
        let e = b
            .restore(&state, Some(&other.checkpoint(true).unwrap()))
            .unwrap_err();
        assert!(e.contains("continues calibration"), "{e}");
        // A level's checkpoint is not a calibration.
        let e = b.restore(&state, Some(&state)).unwrap_err();
        assert!(e.contains("does not carry the calibration"), "{e}");

        // Restored with its own, it goes on exactly as the original does.
        b.restore(&state, Some(&calibration)).unwrap();
        assert_eq!(b.checkpoint(false).unwrap(), state);
        assert_eq!(b.checkpoint(true).unwrap(), with);
        let Some(next) = planner.next_level(&[out.summary]) else {
            panic!("a 16x12 projector has more than one level");
        };
        let outs = rig.level(&next, &mut [&mut a, &mut b]);
        assert_eq!(outs[0], outs[1]);
        assert!(outs[0]
            .entries
            .as_ref()
            .is_some_and(|e| !e.entries.is_empty()));
        assert_eq!(a.checkpoint(false).unwrap(), b.checkpoint(false).unwrap());

        // The calibration's checkpoint alone restores too.
        let mut c = rig.pipeline();
        c.restore(&calibration, None).unwrap();
        assert_eq!(c.checkpoint(true).unwrap(), calibration);
    }

    /// A capture merges into fresh memory only until its tracker has
    /// buffers to hand back: at most one level's worth of frames, however
    /// many levels follow.
    #[test]
    fn merges_reuse_the_buffers_of_earlier_levels() {
        let mut rig = Rig::new(3);
        let (mut pl, cal) = rig.calibrated();
        let mut planner = rig.settings.planner(rig.projector);
        let mut widest = 0;
        let mut summaries = vec![cal.summary];
        while let Some(plan) = planner.next_level(&summaries) {
            widest = widest.max(plan.frames.len());
            summaries = vec![rig.level(&plan, &mut [&mut pl]).pop().unwrap().summary];
        }
        let Merges { fresh, reused } = pl.merges;
        let merges = fresh + reused;
        assert!(
            merges > 2 * (widest + 1),
            "{merges} merges: too few levels to tell"
        );
        assert!(
            fresh <= widest + 1,
            "{fresh} of {merges} merges into fresh memory; the widest level has {widest} frames"
        );
    }
}
