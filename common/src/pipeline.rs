//! What happens to one camera's (or sub-view's) frames, in the same order on a
//! node agent and in the in-process capture: floodlit and dark calibration
//! brackets, the dark reference and noise floor, the HDR merge of every level
//! frame, and the pixel tracker that turns merged images into T entries.
//!
//! Sans-IO: frames go in, T entries and level summaries come out. Never reads a
//! clock, never blocks, never talks to a camera.

use crate::acquisition::{LevelOutput, LevelPlan, PixelTracker, Rgb};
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
    /// The HDR noise floor, radiometric units.
    pub noise_floor: f32,
    /// The merged floodlit image.
    pub flood: Vec<Rgb>,
    /// The tracker's output for the floodlit frame (the root level).
    pub output: LevelOutput,
}

/// What a pipeline keeps between levels: enough to resume a capture.
#[derive(Serialize, Deserialize)]
struct Checkpoint {
    version: u32,
    pixels: u64,
    response: SensorResponse,
    dark: DarkReference,
    params: MergeParams,
    tracker: Vec<u8>,
}

const CHECKPOINT_VERSION: u32 = 2;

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
                floor_dn: 0.0,
                headroom_dn: settings.headroom_dn,
            },
            tracker: None,
        }
    }

    pub fn pixels(&self) -> usize {
        self.pixels
    }

    /// Adds floodlit exposures (kept sorted by exposure time). Returns whether the
    /// shortest floodlit exposure so far saturates somewhere, in which case the
    /// capture adds a shorter one.
    pub fn add_flood(&mut self, frames: Vec<RawFrame>) -> bool {
        self.flood_raw.extend(frames);
        self.flood_raw.sort_by_key(|f| f.exposure_us);
        saturates(&self.flood_raw[0], &self.response, &self.params)
    }

    /// The exposures the floodlit frame was taken at; the dark frames repeat them.
    pub fn flood_exposures(&self) -> Vec<u32> {
        self.flood_raw.iter().map(|f| f.exposure_us).collect()
    }

    /// Adds one dark bracket (taken at [`Self::flood_exposures`]).
    pub fn add_dark(&mut self, frames: Vec<RawFrame>) {
        self.darks.push(frames);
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
        self.params.floor_dn = self.settings.noise_sigmas * dark.noise_dn.max(0.29);
        let noise_floor = dark.noise_floor(
            self.settings.noise_sigmas,
            self.settings.bracket.gain,
            &self.response,
        );
        let dark_noise_dn = dark.noise_dn;
        self.dark = Some(dark);
        let flood_raw = std::mem::take(&mut self.flood_raw);
        let flood = self.merge(&flood_raw);
        self.flood_raw = flood_raw;
        let flood = flood?;
        let mut tracker = self
            .settings
            .scheme
            .tracker(self.projector, self.pixels, noise_floor);
        let mut output = tracker.calibrate(&flood);
        output.summary.ceilings = self.dark.as_ref().expect("just built").ceilings(
            self.settings.bracket.gain,
            &self.response,
            &self.params,
        );
        self.tracker = Some(tracker);
        self.flood_raw.clear();
        self.darks.clear();
        Ok(Calibration {
            dark_noise_dn,
            noise_floor,
            flood,
            output,
        })
    }

    /// Merges one bracket into an HDR image (after calibration), into a
    /// buffer the tracker has done with where it has one (fresh memory
    /// costs a page fault per 4 KiB).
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
            Some(buffer) if buffer.len() == self.pixels => buffer,
            _ => vec![[0.0; 3]; self.pixels],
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
    /// (`quantise_sigmas` dark-noise sigmas, radiometric units; 0 before
    /// calibration or when off).
    pub fn value_quantum(&self) -> f32 {
        let Some(dark) = &self.dark else {
            return 0.0;
        };
        let sigma = dark.noise_floor(1.0, self.settings.bracket.gain, &self.response);
        self.settings.quantise_sigmas * sigma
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

    pub fn end_level(&mut self) -> Result<LevelOutput, String> {
        Ok(self.tracker()?.end_level())
    }

    /// The pipeline's state after calibration or a level (opaque bytes).
    pub fn checkpoint(&self) -> Result<Vec<u8>, String> {
        let (Some(dark), Some(tracker)) = (&self.dark, &self.tracker) else {
            return Err("checkpoint before calibration".into());
        };
        let c = Checkpoint {
            version: CHECKPOINT_VERSION,
            pixels: self.pixels as u64,
            response: self.response.clone(),
            dark: dark.clone(),
            params: self.params,
            tracker: tracker.save_state(),
        };
        Ok(postcard::to_allocvec(&c).expect("checkpoint serialises"))
    }

    /// Restores a [`Self::checkpoint`] of a pipeline of the same camera and settings.
    pub fn restore(&mut self, bytes: &[u8]) -> Result<(), String> {
        let c: Checkpoint =
            postcard::from_bytes(bytes).map_err(|e| format!("pipeline checkpoint: {e}"))?;
        if c.version != CHECKPOINT_VERSION || c.pixels != self.pixels as u64 {
            return Err(format!(
                "pipeline checkpoint version {} of {} pixels, this camera has {} (version {CHECKPOINT_VERSION})",
                c.version, c.pixels, self.pixels
            ));
        }
        let mut tracker = self
            .settings
            .scheme
            .tracker(self.projector, self.pixels, 0.0);
        tracker.load_state(&c.tracker)?;
        self.response = c.response;
        self.dark = Some(c.dark);
        self.params = c.params;
        self.tracker = Some(tracker);
        self.flood_raw.clear();
        self.darks.clear();
        Ok(())
    }
}
