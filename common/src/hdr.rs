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
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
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

    /// For every exposure (shortest first), the brightest radiometric value the
    /// camera measures at it without any sample reaching saturation, taking
    /// the brightest dark level of any pixel.
    pub fn ceilings(
        &self,
        gain: f32,
        response: &SensorResponse,
        params: &MergeParams,
    ) -> Vec<(u32, f32)> {
        let top = response.lin(response.max_dn) - params.headroom_dn;
        self.exposures_us
            .iter()
            .zip(&self.mean)
            .map(|(&e, mean)| {
                let dark = mean
                    .iter()
                    .flat_map(|v| v.iter().copied())
                    .fold(0.0f32, f32::max);
                let scale = e as f32 * gain * response.radiometric_scale;
                (e, ((top - dark) / scale).max(0.0))
            })
            .collect()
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
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct MergeParams {
    /// Samples less than this many DN above the dark level get zero weight.
    pub floor_dn: f32,
    /// Samples within this many DN of `max_dn` get zero weight (saturation).
    pub headroom_dn: f32,
}

/// Whether some sample of `frame` is at saturation (where the merge gives it no weight).
pub fn saturates(frame: &RawFrame, response: &SensorResponse, params: &MergeParams) -> bool {
    let top = response.lin(response.max_dn) - params.headroom_dn;
    frame
        .data
        .iter()
        .any(|v| v.iter().any(|&z| response.lin(z) >= top))
}

/// Merges one bracket into radiometric RGB values.
pub fn merge(
    frames: &[RawFrame],
    dark: &DarkReference,
    response: &SensorResponse,
    params: &MergeParams,
) -> Vec<Rgb> {
    assert!(!frames.is_empty());
    let mut out = vec![[0.0f32; 3]; frames[0].data.len()];
    merge_into(frames, dark, response, params, &mut out);
    out
}

/// [`merge`] into `out`, one value per pixel (a buffer used before costs
/// no page faults).
pub fn merge_into(
    frames: &[RawFrame],
    dark: &DarkReference,
    response: &SensorResponse,
    params: &MergeParams,
    out: &mut [Rgb],
) {
    merge_with(Kernel::best(), frames, dark, response, params, out)
}

/// The vector instructions the fused merge is compiled for; every kernel
/// gives the same bits.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Kernel {
    Plain,
    #[cfg(target_arch = "x86_64")]
    Avx2,
    /// Twice the registers of AVX2 (the sums of eight exposures stay in
    /// them) and 16 lanes.
    #[cfg(target_arch = "x86_64")]
    Avx512,
}

impl Kernel {
    /// The kernels this CPU runs, best last.
    fn available() -> Vec<Kernel> {
        #[allow(unused_mut)]
        let mut k = vec![Kernel::Plain];
        #[cfg(target_arch = "x86_64")]
        {
            if std::arch::is_x86_feature_detected!("avx2") {
                k.push(Kernel::Avx2);
            }
            if std::arch::is_x86_feature_detected!("avx512f")
                && std::arch::is_x86_feature_detected!("avx512vl")
            {
                k.push(Kernel::Avx512);
            }
        }
        k
    }

    /// The widest kernel this CPU runs (asked once).
    fn best() -> Kernel {
        static BEST: std::sync::OnceLock<Kernel> = std::sync::OnceLock::new();
        *BEST.get_or_init(|| *Kernel::available().last().expect("the plain kernel"))
    }
}

fn merge_with(
    kernel: Kernel,
    frames: &[RawFrame],
    dark: &DarkReference,
    response: &SensorResponse,
    params: &MergeParams,
    out: &mut [Rgb],
) {
    assert!(!frames.is_empty());
    let n = frames[0].data.len();
    assert_eq!(out.len(), n, "merge into a buffer of another size");
    let top = response.lin(response.max_dn) - params.headroom_dn;
    let inputs: Vec<Run> = frames
        .iter()
        .map(|f| {
            assert_eq!(f.data.len(), n, "frames of one bracket differ in size");
            let dark = dark.for_exposure(f.exposure_us).as_flattened();
            assert_eq!(dark.len(), 3 * n, "dark frame of another size");
            let scale = f.exposure_us as f32 * f.gain * response.radiometric_scale;
            Run {
                raw: f.data.as_flattened(),
                dark,
                scale,
                top,
                floor_dn: params.floor_dn,
                per_scale: 1.0 / scale,
                per_half_top: 2.0 / top,
            }
        })
        .collect();
    out.as_flattened_mut()
        .par_chunks_mut(3 * MERGE_CHUNK)
        .enumerate()
        .for_each(|(i, out)| {
            let at = i * 3 * MERGE_CHUNK;
            // Brackets of up to 8 exposures with the count known to the
            // compiler (vectorised); longer ones, rare, sample by sample.
            macro_rules! fused {
                ($($n:literal)+) => {
                    match inputs.len() {
                        $($n => {
                            let runs: [Run; $n] =
                                std::array::from_fn(|e| inputs[e].at(at, out.len()));
                            return merge_fused(kernel, &runs, response, out);
                        })+
                        _ => {}
                    }
                };
            }
            fused!(1 2 3 4 5 6 7 8);
            let runs: Vec<Run> = inputs.iter().map(|e| e.at(at, out.len())).collect();
            for (j, o) in out.iter_mut().enumerate() {
                let mut sums = SampleSums::default();
                for r in &runs {
                    sums.add(r, response.lin(r.raw[j]), r.dark[j]);
                }
                *o = sums.value();
            }
        });
}

/// The merge of `N` exposures' runs of samples into `out`, each sample's
/// exposures one after the other with its sums in registers (so a sample's
/// bytes are read once and nothing else is), 8 or 16 samples at a time
/// with the vector instructions of `kernel`; [`SampleSums`] is the
/// arithmetic.
fn merge_fused<const N: usize>(
    kernel: Kernel,
    runs: &[Run; N],
    response: &SensorResponse,
    out: &mut [f32],
) {
    match kernel {
        Kernel::Plain => merge_fused_any(runs, response, out),
        // SAFETY (both): `Kernel::available` lists a kernel only where the
        // CPU has its instructions.
        #[cfg(target_arch = "x86_64")]
        Kernel::Avx2 => unsafe { merge_fused_avx2(runs, response, out) },
        #[cfg(target_arch = "x86_64")]
        Kernel::Avx512 => unsafe { merge_fused_avx512(runs, response, out) },
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn merge_fused_avx2<const N: usize>(
    runs: &[Run; N],
    response: &SensorResponse,
    out: &mut [f32],
) {
    merge_fused_any(runs, response, out)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512vl,avx2")]
unsafe fn merge_fused_avx512<const N: usize>(
    runs: &[Run; N],
    response: &SensorResponse,
    out: &mut [f32],
) {
    merge_fused_any(runs, response, out)
}

#[inline(always)]
fn merge_fused_any<const N: usize>(runs: &[Run; N], response: &SensorResponse, out: &mut [f32]) {
    if response.linearise.is_empty() {
        fused_samples(runs, f32::from, out)
    } else {
        fused_samples(runs, |z| response.lin(z), out)
    }
}

#[inline(always)]
fn fused_samples<const N: usize>(runs: &[Run; N], lin: impl Fn(u16) -> f32, out: &mut [f32]) {
    let len = out.len();
    let raw: [&[u16]; N] = std::array::from_fn(|e| &runs[e].raw[..len]);
    let dark: [&[f32]; N] = std::array::from_fn(|e| &runs[e].dark[..len]);
    for j in 0..len {
        let mut sums = SampleSums::default();
        for e in 0..N {
            sums.add(&runs[e], lin(raw[e][j]), dark[e][j]);
        }
        out[j] = sums.value();
    }
}

/// One sample's running sums over the exposures of its bracket, shortest
/// exposure first, without a branch (the loops over samples vectorise).
#[derive(Clone, Copy, Default)]
struct SampleSums {
    num: f32,
    den: f32,
    /// The longest exposure's value where the sample was at or below the floor.
    low: f32,
    has_low: bool,
    /// The shortest exposure's value where the sample was saturated.
    high: f32,
    has_high: bool,
}

impl SampleSums {
    /// Adds the exposure `run`'s sample, `z` linear DN over the dark level `d`.
    /// Rust never fuses a multiply and an add, so vector and scalar code give
    /// the same bits.
    #[inline(always)]
    fn add(&mut self, run: &Run, z: f32, d: f32) {
        let Run {
            scale,
            top,
            floor_dn,
            per_scale,
            per_half_top,
            ..
        } = *run;
        let lo = d + floor_dn;
        let signal = z - d;
        let saturated = z >= top;
        // `&`, not `&&`: no branch.
        let low = !saturated & (z <= lo);
        // Debevec and Malik's hat over the sensor's linear range [0, top],
        // zero at both ends, times exposure: longer exposures of the same
        // value carry less relative noise. (No division here: a division
        // per sample and exposure was most of the merge's time.)
        let w = 1.0 - (z * per_half_top - 1.0).abs();
        let used = !saturated & !low;
        self.num += if used { w * signal } else { 0.0 };
        self.den += if used { w * scale } else { 0.0 };
        let value = signal * per_scale;
        // The last low one is the longest, the first saturated one the shortest.
        self.low = if low { value } else { self.low };
        self.has_low |= low;
        let first_high = saturated & !self.has_high;
        self.high = if first_high { value } else { self.high };
        self.has_high |= saturated;
    }

    /// The weighted mean; where no exposure had weight, the longest low or
    /// the shortest saturated exposure's value (0 if neither).
    #[inline(always)]
    fn value(&self) -> f32 {
        let fallback = if self.has_low {
            self.low
        } else if self.has_high {
            self.high
        } else {
            0.0
        };
        if self.den > 0.0 {
            self.num / self.den
        } else {
            fallback
        }
    }
}

/// One exposure's samples (R, G, B of each pixel, of the frame or of a run
/// of it), and what the merge compares them with.
#[derive(Clone, Copy)]
struct Run<'a> {
    raw: &'a [u16],
    dark: &'a [f32],
    /// Radiometric units to DN: exposure x gain x the sensor's scale.
    scale: f32,
    /// Linear DN from which a sample counts as saturated.
    top: f32,
    /// Samples this many DN above the dark level or less get no weight.
    floor_dn: f32,
    /// `1 / scale`.
    per_scale: f32,
    /// `2 / top`.
    per_half_top: f32,
}

impl<'a> Run<'a> {
    /// Samples `at..at + len` of this run.
    fn at(&self, at: usize, len: usize) -> Run<'a> {
        Run {
            raw: &self.raw[at..at + len],
            dark: &self.dark[at..at + len],
            ..*self
        }
    }
}

/// Samples per channel a merge task takes (a few per core's L1).
const MERGE_CHUNK: usize = 1024;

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

    /// The merge as its definition reads, one sample at a time.
    fn merge_one_at_a_time(
        frames: &[RawFrame],
        dark: &DarkReference,
        response: &SensorResponse,
        params: &MergeParams,
    ) -> Vec<Rgb> {
        let top = response.lin(response.max_dn) - params.headroom_dn;
        (0..frames[0].data.len())
            .map(|k| {
                let mut out = [0.0f32; 3];
                for (c, o) in out.iter_mut().enumerate() {
                    let (mut num, mut den) = (0.0f32, 0.0f32);
                    let mut fallback = None;
                    for f in frames {
                        let scale = f.exposure_us as f32 * f.gain * response.radiometric_scale;
                        let z = response.lin(f.data[k][c]);
                        let d = dark.for_exposure(f.exposure_us)[k][c];
                        let lo = d + params.floor_dn;
                        // Reciprocals taken once, as the merge does.
                        let (per_scale, per_half_top) = (1.0 / scale, 2.0 / top);
                        if z >= top {
                            fallback.get_or_insert((z - d) * per_scale);
                        } else if z <= lo {
                            fallback = Some((z - d) * per_scale);
                        } else {
                            let w = 1.0 - (z * per_half_top - 1.0).abs();
                            num += w * (z - d);
                            den += w * scale;
                        }
                    }
                    *o = if den > 0.0 {
                        num / den
                    } else {
                        fallback.unwrap_or(0.0)
                    };
                }
                out
            })
            .collect()
    }

    /// The vectorised merge gives the same bits as the definition, over
    /// samples below the floor, saturated, in between, and every mix of them
    /// across a bracket (in any order), for a linear and a non-linear sensor,
    /// and over more pixels than one task takes.
    #[test]
    fn merge_equals_its_definition_sample_by_sample() {
        // Brackets of 1 to 8 exposures take the fused pass, longer ones the
        // per-sample sums.
        for kernel in Kernel::available() {
            for count in [1, 3, 4, 8, 9] {
                merge_of_a_bracket_equals_its_definition(kernel, count);
            }
        }
    }

    fn merge_of_a_bracket_equals_its_definition(kernel: Kernel, count: usize) {
        let mut rng = crate::sim::Rng::new(11);
        let n = 3 * MERGE_CHUNK + 17;
        let exposures = &[4000u32, 250, 1000, 16000, 500, 64000, 2000, 8000, 125][..count];
        let dark = DarkReference {
            exposures_us: exposures.to_vec(),
            mean: exposures
                .iter()
                .map(|_| {
                    (0..n)
                        .map(|_| [0; 3].map(|_: u8| 60.0 + 8.0 * rng.uniform()))
                        .collect()
                })
                .collect(),
            noise_dn: 2.0,
        };
        // Per sample: half uniform over the whole range in every exposure
        // (some saturate, some sit at the floor), a quarter saturated in
        // every exposure, a quarter at the floor in every one (where only the
        // fallback decides the value: the shortest saturated exposure's, the
        // longest low one's).
        let modes: Vec<u32> = (0..3 * n).map(|_| (rng.uniform() * 4.0) as u32).collect();
        let frames: Vec<RawFrame> = exposures
            .iter()
            .map(|&exposure_us| RawFrame {
                exposure_us,
                gain: 1.5,
                data: (0..n)
                    .map(|k| {
                        [0, 1, 2].map(|c| match modes[3 * k + c] {
                            2 => 4085 + (rng.uniform() * 10.0) as u16,
                            3 => 50 + (rng.uniform() * 10.0) as u16,
                            _ => (rng.uniform() * 4096.0).min(4095.0) as u16,
                        })
                    })
                    .collect(),
            })
            .collect();
        let params = MergeParams {
            floor_dn: 5.0,
            headroom_dn: 16.0,
        };
        let linear = SensorResponse {
            max_dn: 4095,
            radiometric_scale: 0.75,
            linearise: vec![],
        };
        let gamma = SensorResponse {
            linearise: (0..=4095)
                .map(|z| 4095.0 * (z as f32 / 4095.0).powf(2.2))
                .collect(),
            ..linear.clone()
        };
        for response in [&linear, &gamma] {
            let mut fast = vec![[0.0f32; 3]; n];
            merge_with(kernel, &frames, &dark, response, &params, &mut fast);
            let slow = merge_one_at_a_time(&frames, &dark, response, &params);
            let mismatches = fast
                .iter()
                .flatten()
                .zip(slow.iter().flatten())
                .filter(|(a, b)| a.to_bits() != b.to_bits())
                .count();
            assert_eq!(
                mismatches,
                0,
                "of {} samples, {count} exposures, {kernel:?}",
                3 * n
            );
            // Every branch of the definition was taken.
            let top = response.lin(4095) - params.headroom_dn;
            let all = frames.iter().flat_map(|f| f.data.iter().flatten());
            assert!(all.clone().any(|&z| response.lin(z) >= top));
            assert!(all
                .clone()
                .any(|&z| response.lin(z) <= 60.0 + params.floor_dn));
        }
    }
}

/// Recovers the inverse response of a non-linear sensor from brackets of a static
/// scene (Debevec & Malik 1997, "gsolve"): `frames[e]` is one exposure of the
/// bracket, all of the same scene. Returns a lookup table `raw DN -> linear DN`
/// for every DN `0..=max_dn`, pinned so that `black_dn` maps to itself and
/// `max_dn` to itself (the curve is defined only up to scale; the pins make a
/// linear sensor's table the identity).
///
/// `samples` pixels are taken on a fixed stride; `lambda` weighs smoothness.
///
/// Near black the samples thin out and the log curve is steepest, so the fit
/// is only trusted down to the lowest bin with data; below it the curve follows
/// the power law (`linear ~ (z - black)^k`) fitted to the trusted bins just above
/// and reaches zero at black. The result is non-decreasing, as every camera's
/// response is (an unconstrained fit had turned upwards below the data and,
/// for one noise draw in 24, mapped black above saturation).
pub fn recover_response(
    frames: &[RawFrame],
    max_dn: u16,
    black_dn: f32,
    samples: usize,
    lambda: f64,
) -> Vec<f32> {
    const BINS: usize = 256;
    let n_px = frames[0].data.len();
    let bin = |z: u16| (z as usize * BINS / (max_dn as usize + 1)).min(BINS - 1);
    let weight = |b: usize| {
        let b = b as f64;
        let mid = (BINS as f64 - 1.0) / 2.0;
        (mid + 1.0 - (b - mid).abs()) / (mid + 1.0)
    };
    // Sample pixels (and channels) whose bracket spans some of the range.
    let stride = (n_px / samples.max(1)).max(1);
    let mut picks: Vec<(usize, usize)> = Vec::new();
    for k in (0..n_px).step_by(stride) {
        for c in 0..3 {
            let lo = frames.iter().map(|f| f.data[k][c]).min().unwrap();
            let hi = frames.iter().map(|f| f.data[k][c]).max().unwrap();
            if hi > lo + (max_dn / 64) && picks.len() < samples * 3 {
                picks.push((k, c));
            }
        }
    }
    let n = BINS + picks.len();
    let mut ata = vec![0.0f64; n * n];
    let mut atb = vec![0.0f64; n];
    let mut add_row = |terms: &[(usize, f64)], rhs: f64| {
        for &(i, a) in terms {
            atb[i] += a * rhs;
            for &(j, b) in terms {
                ata[i * n + j] += a * b;
            }
        }
    };
    // Saturated and black samples say nothing about the curve: zero weight.
    let top = (max_dn as f32 * 0.98) as u16;
    let bottom = (black_dn + (max_dn as f32 - black_dn) * 0.005) as u16;
    let mut support = [0usize; BINS];
    for (s, &(k, c)) in picks.iter().enumerate() {
        for f in frames {
            let z = f.data[k][c];
            if z >= top || z <= bottom {
                continue;
            }
            support[bin(z)] += 1;
            let w = weight(bin(z));
            let ln_t = (f.exposure_us as f64 * f.gain as f64).ln();
            add_row(&[(bin(z), w), (BINS + s, -w)], w * ln_t);
        }
    }
    add_row(&[(BINS / 2, 1.0)], 0.0);
    for b in 1..BINS - 1 {
        let w = lambda * weight(b);
        add_row(&[(b - 1, w), (b, -2.0 * w), (b + 1, w)], 0.0);
    }
    for i in 0..n {
        ata[i * n + i] += 1e-9;
    }
    let g = solve_spd(&mut ata, &mut atb, n);
    // Linear value per bin centre, up to scale; then pin at black and saturation.
    let mut lin_bin: Vec<f64> = (0..BINS).map(|b| g[b].exp()).collect();
    // Below the lowest of the bins with data that reach down from the middle:
    // the power law of the trusted bins just above, zero at black.
    const MIN_SUPPORT: usize = 3;
    let centre = |b: usize| (b as f64 + 0.5) * (max_dn as f64 + 1.0) / BINS as f64;
    let mut low = BINS / 2;
    while low > 0 && support[low - 1] >= MIN_SUPPORT && centre(low - 1) > black_dn as f64 {
        low -= 1;
    }
    let fit: Vec<(f64, f64)> = (low..(low + 8).min(BINS / 2))
        .filter(|&b| centre(b) > black_dn as f64 + 0.5)
        .map(|b| ((centre(b) - black_dn as f64).ln(), g[b]))
        .collect();
    if fit.len() >= 2 {
        let m = fit.len() as f64;
        let (mx, my) = (
            fit.iter().map(|p| p.0).sum::<f64>() / m,
            fit.iter().map(|p| p.1).sum::<f64>() / m,
        );
        let sxx: f64 = fit.iter().map(|p| (p.0 - mx).powi(2)).sum();
        let sxy: f64 = fit.iter().map(|p| (p.0 - mx) * (p.1 - my)).sum();
        let k = (sxy / sxx.max(1e-12)).clamp(0.2, 5.0);
        let (x0, g0) = ((centre(low) - black_dn as f64).max(0.5).ln(), g[low]);
        for (b, l) in lin_bin.iter_mut().enumerate().take(low) {
            let d = centre(b) - black_dn as f64;
            *l = if d > 0.0 {
                (g0 + k * (d.ln() - x0)).exp()
            } else {
                0.0
            };
        }
    }
    // Non-decreasing, outwards from the middle (the best determined bins).
    for b in (0..BINS / 2).rev() {
        lin_bin[b] = lin_bin[b].min(lin_bin[b + 1]);
    }
    for b in BINS / 2 + 1..BINS {
        lin_bin[b] = lin_bin[b].max(lin_bin[b - 1]);
    }
    let interp = |z: f64| -> f64 {
        let t = (z / (max_dn as f64 + 1.0) * BINS as f64 - 0.5).clamp(0.0, (BINS - 1) as f64);
        let i = (t.floor() as usize).min(BINS - 2);
        let f = t - i as f64;
        lin_bin[i] * (1.0 - f) + lin_bin[i + 1] * f
    };
    let (lo, hi) = (interp(black_dn as f64), interp(max_dn as f64));
    if !(hi > lo && hi.is_finite()) {
        // No bracket spanned any of the range: nothing to recover.
        tracing::warn!("no response could be recovered from the floodlit bracket; assuming linear");
        return (0..=max_dn).map(|z| z as f32).collect();
    }
    let span = (max_dn as f64 - black_dn as f64) / (hi - lo);
    (0..=max_dn as usize)
        .map(|z| (black_dn as f64 + (interp(z as f64) - lo) * span) as f32)
        .collect()
}

/// Solves `A x = b` for a symmetric positive definite `A` (n x n, row-major) by Cholesky.
fn solve_spd(a: &mut [f64], b: &mut [f64], n: usize) -> Vec<f64> {
    for j in 0..n {
        let mut d = a[j * n + j];
        for k in 0..j {
            d -= a[j * n + k] * a[j * n + k];
        }
        let d = d.max(1e-300).sqrt();
        a[j * n + j] = d;
        for i in j + 1..n {
            let mut s = a[i * n + j];
            for k in 0..j {
                s -= a[i * n + k] * a[j * n + k];
            }
            a[i * n + j] = s / d;
        }
    }
    let mut y = vec![0.0; n];
    for i in 0..n {
        let mut s = b[i];
        for k in 0..i {
            s -= a[i * n + k] * y[k];
        }
        y[i] = s / a[i * n + i];
    }
    let mut x = vec![0.0; n];
    for i in (0..n).rev() {
        let mut s = y[i];
        for k in i + 1..n {
            s -= a[k * n + i] * x[k];
        }
        x[i] = s / a[i * n + i];
    }
    x
}

#[cfg(test)]
mod response_tests {
    use super::*;
    use crate::sim::{Rng, SensorModel};

    #[test]
    fn debevec_malik_recovers_a_gamma_response() {
        let sensor = SensorModel {
            gamma: 2.2,
            shot_noise: false,
            read_noise_dn: 0.5,
            ..SensorModel::default()
        };
        // A ramp of radiances over four decades, one bracket.
        let radiance: Vec<[f32; 3]> = (0..4000)
            .map(|i| [1e-3 * 10f32.powf(i as f32 / 1000.0); 3])
            .collect();
        let frames: Vec<RawFrame> = [1000, 4000, 16000, 64000]
            .iter()
            .enumerate()
            .map(|(i, &t)| sensor.expose(&radiance, t, 1.0, Rng::new(i as u64)))
            .collect();
        let lut = recover_response(&frames, sensor.max_dn(), sensor.black_level_dn, 200, 20.0);
        // The true inverse: z = b + R (x)^(1/g)  =>  linear = b + R ((z - b)/R)^g.
        let (b, r) = (
            sensor.black_level_dn,
            sensor.max_dn() as f32 - sensor.black_level_dn,
        );
        let mut worst = 0.0f32;
        for z in (400..3900).step_by(50) {
            let truth = b + r * ((z as f32 - b) / r).powf(2.2);
            let rel = (lut[z] - truth).abs() / (truth - b);
            worst = worst.max(rel);
        }
        // Sensor noise alone puts the worst at 0.036-0.061 (12 realisations
        // each of two noise generators); a gamma off by 0.1 is 0.28 off at
        // z = 400, a linear response 19.
        assert!(worst < 0.08, "worst relative error {worst}");
    }
}
