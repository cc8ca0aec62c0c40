//! High dynamic range capture: exposure brackets, the dark reference, and the
//! merge of a bracket into one radiometric image.
//!
//! A merged value is in the scene's own units: the dark frame (sensor black level
//! plus the projector's stray light) is subtracted exposure by exposure, then
//! exposure time, gain and the camera's radiometric scale are divided out. Sample
//! weights are zero at both ends of the sensor range, so saturated samples and
//! samples in the noise floor never enter the average. Pure functions; no clock.

use crate::acquisition::Rgb;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

/// The exposures taken of one projector frame.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Bracket {
    /// Exposure times, shortest first, in microseconds.
    pub exposures_us: Vec<u32>,
    /// Analog gain (1 = unity).
    #[serde(default = "unity")]
    pub gain: f32,
}

fn unity() -> f32 {
    1.0
}

impl Bracket {
    pub fn validate(&self) -> Result<(), String> {
        if self.exposures_us.is_empty() {
            return Err("bracket has no exposures".into());
        }
        if self.exposures_us.contains(&0) {
            return Err("bracket exposure of 0 us".into());
        }
        if !self.exposures_us.windows(2).all(|w| w[0] < w[1]) {
            return Err(format!(
                "bracket exposures {:?} must increase strictly",
                self.exposures_us
            ));
        }
        if !(self.gain > 0.0 && self.gain.is_finite()) {
            return Err(format!("bracket gain {} must be positive", self.gain));
        }
        Ok(())
    }

    pub fn total_us(&self) -> u64 {
        self.exposures_us.iter().map(|&e| e as u64).sum()
    }
}

/// One exposure of a camera: RGB digital numbers, row-major.
#[derive(Clone, Debug, PartialEq)]
pub struct RawFrame {
    pub exposure_us: u32,
    pub gain: f32,
    pub data: Vec<[u16; 3]>,
}

/// What the merge must know of the sensor.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SensorResponse {
    /// Largest digital number (4095 for 12 bits).
    pub max_dn: u16,
    /// Digital numbers per unit of scene radiance per microsecond at gain 1.
    pub radiometric_scale: f32,
    /// Linearising lookup table `raw DN -> linear DN` for a non-linear sensor
    /// (Debevec-Malik), or empty for a linear one.
    #[serde(default)]
    pub linearise: Vec<f32>,
}

impl SensorResponse {
    #[inline]
    fn lin(&self, z: u16) -> f32 {
        if self.linearise.is_empty() {
            z as f32
        } else {
            self.linearise[z as usize]
        }
    }
}

/// The dark reference: mean raw frame per exposure with the projector black,
/// and the temporal noise measured from it.
#[derive(Clone, Debug, PartialEq)]
pub struct DarkReference {
    pub exposures_us: Vec<u32>,
    /// Per exposure, the mean linearised dark value of every pixel.
    pub mean: Vec<Vec<[f32; 3]>>,
    /// Temporal noise (one sigma) of one dark sample, in DN, at the longest exposure.
    pub noise_dn: f32,
}

impl DarkReference {
    /// Builds the reference from `repeats` brackets taken with the projector black
    /// (`frames[r][e]` is repeat `r`, exposure `e`). At least two repeats give a
    /// noise estimate; one gives `noise_dn = 0`.
    pub fn from_frames(frames: &[Vec<RawFrame>], response: &SensorResponse) -> DarkReference {
        assert!(!frames.is_empty());
        let exposures_us: Vec<u32> = frames[0].iter().map(|f| f.exposure_us).collect();
        let n = frames[0][0].data.len();
        let mean = (0..exposures_us.len())
            .map(|e| {
                let mut m = vec![[0.0f32; 3]; n];
                for rep in frames {
                    for (acc, z) in m.iter_mut().zip(&rep[e].data) {
                        for c in 0..3 {
                            acc[c] += response.lin(z[c]);
                        }
                    }
                }
                let s = 1.0 / frames.len() as f32;
                m.iter_mut().for_each(|v| *v = v.map(|x| x * s));
                m
            })
            .collect();
        let noise_dn = if frames.len() >= 2 {
            let e = exposures_us.len() - 1;
            let (a, b) = (&frames[0][e].data, &frames[1][e].data);
            let var: f64 = a
                .iter()
                .zip(b)
                .map(|(x, y)| {
                    (0..3)
                        .map(|c| ((response.lin(x[c]) - response.lin(y[c])) as f64).powi(2))
                        .sum::<f64>()
                })
                .sum::<f64>()
                / (3 * n) as f64
                / 2.0;
            var.sqrt() as f32
        } else {
            0.0
        };
        DarkReference {
            exposures_us,
            mean,
            noise_dn,
        }
    }

    fn for_exposure(&self, exposure_us: u32) -> &[[f32; 3]] {
        let i = self
            .exposures_us
            .iter()
            .position(|&e| e == exposure_us)
            .unwrap_or_else(|| panic!("no dark frame for exposure {exposure_us} us"));
        &self.mean[i]
    }

    /// The HDR noise floor in radiometric units: `sigmas` standard deviations of a
    /// dark sample at the longest exposure, exposure and gain divided out.
    pub fn noise_floor(&self, sigmas: f32, gain: f32, response: &SensorResponse) -> f32 {
        let t = *self.exposures_us.last().unwrap() as f32;
        // Quantisation alone leaves 1/sqrt(12) DN of noise even on a perfect sensor.
        let sigma = self.noise_dn.max(0.29);
        sigmas * sigma / (t * gain * response.radiometric_scale)
    }
}

/// How samples are weighted.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MergeParams {
    /// Samples less than this many DN above the dark level get zero weight.
    pub floor_dn: f32,
    /// Samples within this many DN of `max_dn` get zero weight (saturation).
    pub headroom_dn: f32,
}

/// Merges one bracket into radiometric RGB values.
pub fn merge(
    frames: &[RawFrame],
    dark: &DarkReference,
    response: &SensorResponse,
    params: &MergeParams,
) -> Vec<Rgb> {
    assert!(!frames.is_empty());
    let n = frames[0].data.len();
    let darks: Vec<&[[f32; 3]]> = frames
        .iter()
        .map(|f| dark.for_exposure(f.exposure_us))
        .collect();
    let top = response.lin(response.max_dn) - params.headroom_dn;
    let scale: Vec<f32> = frames
        .iter()
        .map(|f| f.exposure_us as f32 * f.gain * response.radiometric_scale)
        .collect();
    (0..n)
        .into_par_iter()
        .map(|k| {
            let mut out = [0.0f32; 3];
            for c in 0..3 {
                let (mut num, mut den) = (0.0f32, 0.0f32);
                let mut fallback = None;
                for (i, f) in frames.iter().enumerate() {
                    let z = response.lin(f.data[k][c]);
                    let d = darks[i][k][c];
                    let lo = d + params.floor_dn;
                    let signal = z - d;
                    if z >= top {
                        // Saturated: the shortest such exposure bounds the value from below.
                        fallback.get_or_insert(signal / scale[i]);
                        continue;
                    }
                    if z <= lo {
                        fallback = Some(signal / scale[i]); // the longest unsaturated one wins
                        continue;
                    }
                    // Hat weight, zero at the floor and at saturation, times exposure:
                    // longer exposures of the same value carry less relative noise.
                    let mid = (lo + top) / 2.0;
                    let w = 1.0 - ((z - mid) / (top - mid)).abs();
                    num += w * signal;
                    den += w * scale[i];
                }
                out[c] = if den > 0.0 {
                    num / den
                } else {
                    fallback.unwrap_or(0.0)
                };
            }
            out
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame(exposure_us: u32, z: u16) -> RawFrame {
        RawFrame {
            exposure_us,
            gain: 1.0,
            data: vec![[z, z, z]],
        }
    }

    #[test]
    fn merge_divides_out_exposure_and_skips_saturation() {
        let resp = SensorResponse {
            max_dn: 4095,
            radiometric_scale: 2.0,
            linearise: vec![],
        };
        let dark = DarkReference {
            exposures_us: vec![100, 400, 1600],
            mean: vec![vec![[64.0; 3]]; 3],
            noise_dn: 2.0,
        };
        let params = MergeParams {
            floor_dn: 10.0,
            headroom_dn: 20.0,
        };
        // Radiance 5: 100us -> 64 + 1000, 400us -> 64 + 4000 (near top), 1600us saturated.
        let frames = [frame(100, 1064), frame(400, 4064), frame(1600, 4095)];
        let v = merge(&frames, &dark, &resp, &params);
        // 4064 is within 20 DN of the top: excluded. Only the first sample counts.
        assert!((v[0][0] - 5.0).abs() < 1e-4, "{:?}", v[0]);
        // A dim value: only the longest exposure is above the floor.
        let frames = [frame(100, 65), frame(400, 68), frame(1600, 64 + 32)];
        let v = merge(&frames, &dark, &resp, &params);
        assert!((v[0][0] - 0.01).abs() < 1e-6, "{:?}", v[0]);
    }

    #[test]
    fn noise_floor_scales_with_the_longest_exposure() {
        let resp = SensorResponse {
            max_dn: 4095,
            radiometric_scale: 0.5,
            linearise: vec![],
        };
        let dark = DarkReference {
            exposures_us: vec![10, 1000],
            mean: vec![],
            noise_dn: 3.0,
        };
        assert!((dark.noise_floor(4.0, 2.0, &resp) - 4.0 * 3.0 / 1000.0).abs() < 1e-9);
    }
}
