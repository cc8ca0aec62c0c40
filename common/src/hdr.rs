//! High dynamic range capture: exposure brackets, the dark reference, and the
//! merge of a bracket into one radiometric image.
//!
//! A merged value is in the scene's own units: the dark frame (sensor black level
//! plus the projector's stray light) is subtracted exposure by exposure, then
//! exposure time, gain and the camera's radiometric scale are divided out. Sample
//! weights are zero at saturation; every other sample enters the average, noise
//! and all, so a pixel no light reaches averages to zero. The weights are the
//! inverse of each value's variance, from the noise line the dark repeats
//! measure ([`DarkNoise`]): where read noise dominates, the long exposure
//! carries scale^2 times a short one's weight, where shot noise does, scale
//! times (the sum of the photons). The dark repeats also give each pixel's
//! noise floor ([`DarkReference::pixel_floors`]), the noise of the merge of a
//! pixel no light reaches. Pure functions; no clock.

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
    /// How much of Debevec and Malik's hat over the linear range a
    /// sample's weight takes: none for a linear sensor, all of it for a
    /// curve recovered from a bracket ([`recover_response`]), whose error
    /// varies along it and is largest at its ends (without the hat the
    /// captured energy of the gamma-2.2 test sensor was 3.6 points further
    /// from the truth). At the dark level every exposure reads alike, and
    /// so does its hat: the weights keep their inverse-variance ratios.
    fn hat_share(&self) -> f32 {
        if self.linearise.is_empty() {
            0.0
        } else {
            1.0
        }
    }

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
    /// The temporal noise of a dark sample as a function of its mean.
    pub noise: DarkNoise,
}

/// The temporal noise of a dark sample against its mean (the photon transfer
/// line): variance = `offset_dn2 + per_dn * mean`, in DN, fitted over every
/// pixel and exposure of the dark repeats. Read noise alone makes it flat;
/// the light a projector's black still emits adds photon shot noise that
/// grows with the mean (`per_dn` is then the sensor's DN per electron), and
/// where a camera sees much of the projector's area through each pixel that
/// noise is many times the read noise. The merge weighs samples by the
/// inverse of this variance. The slope rests on dark levels that differ
/// across pixels; where the black sends no light it is (near) zero, and the
/// merge then weighs every level as read noise, favouring long exposures
/// more than shot noise would (unbiased, a little noisier in bright pixels).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct DarkNoise {
    pub offset_dn2: f32,
    pub per_dn: f32,
    /// Dark brackets averaged into the reference (its mean carries 1/repeats
    /// of a sample's variance into every frame it is subtracted from).
    pub repeats: u32,
}

impl DarkNoise {
    /// Noise from quantisation alone: a single repeat, nothing measured.
    pub const QUANTISATION: DarkNoise = DarkNoise {
        offset_dn2: 0.0,
        per_dn: 0.0,
        repeats: 1,
    };

    /// Variance (DN^2) of one sample whose dark mean is `mean` DN; never
    /// below the 1/12 DN^2 of rounding to whole DN.
    pub fn variance(&self, mean: f32) -> f32 {
        (self.offset_dn2 + self.per_dn * mean).max(MIN_VARIANCE)
    }

    /// Fits the line to the samples' (mean, unbiased variance) pairs, binned
    /// by mean: least squares weighted by each bin's count over its variance
    /// of a variance (2 sigma^4 / (repeats - 1) a sample), iterated from
    /// equal weights. Unweighted, the few bright samples, whose variances
    /// scatter by hundreds of DN^2, set the line, and it missed the read
    /// noise at the dark level by more than the read noise itself. A slope
    /// the data do not support (negative) gives a flat line.
    fn fit(bins: &NoiseBins, repeats: u32) -> DarkNoise {
        let used = bins.n.iter().filter(|&&n| n > 0.0).count();
        if used == 0 || repeats < 2 {
            return DarkNoise::QUANTISATION;
        }
        let (mut offset, mut per_dn) = (0.0f64, 0.0f64);
        for round in 0..4 {
            let (mut w, mut wm, mut wv, mut wmm, mut wmv) = (0.0, 0.0, 0.0, 0.0, 0.0);
            for i in 0..NOISE_BINS {
                let n = bins.n[i];
                if n == 0.0 {
                    continue;
                }
                let (m, v) = (bins.m[i] / n, bins.v[i] / n);
                let model = (offset + per_dn * m).max(1.0 / 12.0);
                let weight = if round == 0 { n } else { n / (model * model) };
                w += weight;
                wm += weight * m;
                wv += weight * v;
                wmm += weight * m * m;
                wmv += weight * m * v;
            }
            let (mean_m, mean_v) = (wm / w, wv / w);
            let var_m = wmm / w - mean_m * mean_m;
            let cov = wmv / w - mean_m * mean_v;
            per_dn = if used >= 2 && var_m > 1e-9 {
                (cov / var_m).max(0.0)
            } else {
                0.0
            };
            offset = mean_v - per_dn * mean_m;
        }
        DarkNoise {
            offset_dn2: offset as f32,
            per_dn: per_dn as f32,
            repeats,
        }
    }
}

/// Bins of [`DarkNoise::fit`] over the sample means: per bin the samples,
/// and the sums of their means and variances (f64: millions of samples).
const NOISE_BINS: usize = 256;

struct NoiseBins {
    /// The linear DN of bin 0's lower edge, and bins per DN.
    from: f32,
    per_dn: f32,
    n: Vec<f64>,
    m: Vec<f64>,
    v: Vec<f64>,
}

impl NoiseBins {
    fn new(from: f32, to: f32) -> Self {
        NoiseBins {
            from,
            per_dn: NOISE_BINS as f32 / (to - from).max(1.0),
            n: vec![0.0; NOISE_BINS],
            m: vec![0.0; NOISE_BINS],
            v: vec![0.0; NOISE_BINS],
        }
    }

    fn add(&mut self, m: f64, v: f64) {
        let i = (((m as f32 - self.from) * self.per_dn) as usize).min(NOISE_BINS - 1);
        self.n[i] += 1.0;
        self.m[i] += m;
        self.v[i] += v;
    }

    fn join(mut self, o: NoiseBins) -> Self {
        for i in 0..NOISE_BINS {
            self.n[i] += o.n[i];
            self.m[i] += o.m[i];
            self.v[i] += o.v[i];
        }
        self
    }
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
        // The noise line from every sample that no repeat saw at either end
        // of the sensor's range and whose mean is in the lower three
        // quarters of it (samples within a few sigmas of saturation lose the
        // top of their spread, short of reaching it).
        let top = response.lin(response.max_dn);
        let bottom = response.lin(0);
        let fit_below = bottom + 0.75 * (top - bottom);
        let repeats = frames.len();
        // Chunk by chunk in parallel, summed in order (the same bits every run).
        let chunks: Vec<(usize, usize)> = (0..exposures_us.len())
            .flat_map(|e| (0..n).step_by(MERGE_CHUNK).map(move |at| (e, at)))
            .collect();
        let sums = chunks
            .into_par_iter()
            .map(|(e, at)| {
                let mut sums = NoiseBins::new(bottom, fit_below);
                for j in at..(at + MERGE_CHUNK).min(n) {
                    for c in 0..3 {
                        let (mut s, mut ss, mut clipped) = (0.0f64, 0.0f64, false);
                        for rep in frames {
                            let z = response.lin(rep[e].data[j][c]);
                            clipped |= z >= top || z <= bottom;
                            s += z as f64;
                            ss += (z as f64) * (z as f64);
                        }
                        let r = repeats as f64;
                        let m = s / r;
                        if !clipped && m < fit_below as f64 {
                            sums.add(m, (ss - s * m) / (r - 1.0).max(1.0));
                        }
                    }
                }
                sums
            })
            .collect::<Vec<_>>()
            .into_iter()
            .fold(NoiseBins::new(bottom, fit_below), NoiseBins::join);
        DarkReference {
            exposures_us,
            mean,
            noise_dn,
            noise: DarkNoise::fit(&sums, repeats as u32),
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

    /// The variance model of this reference's merges ([`MeasurementNoise`]).
    pub fn measurement_noise(
        &self,
        gain: f32,
        response: &SensorResponse,
        params: &MergeParams,
    ) -> MeasurementNoise {
        let top = response.lin(response.max_dn) - params.headroom_dn;
        let peak = |v: &[f32; 3]| v[0].max(v[1]).max(v[2]);
        // The sensor's bias: the median dark level of the shortest exposure.
        let bias = self.mean.first().map_or(0.0, |m| {
            let mut d: Vec<f32> = m.iter().map(peak).collect();
            if d.is_empty() {
                return 0.0;
            }
            let mid = d.len() / 2;
            *d.select_nth_unstable_by(mid, f32::total_cmp).1
        });
        let longest = self.exposures_us.last().copied().unwrap_or(1).max(1) as f32;
        MeasurementNoise {
            scales: self
                .exposures_us
                .iter()
                .map(|&e| {
                    let scale = e as f32 * gain * response.radiometric_scale;
                    (scale, e as f32 / longest, 1.0 / (scale * scale))
                })
                .collect(),
            top,
            noise: self.noise,
            with_reference: 1.0 + 1.0 / self.noise.repeats.max(1) as f32,
            bias,
            dark: self.mean.last().map_or(Vec::new(), |m| {
                m.iter().map(|v| (peak(v) - bias).max(0.0)).collect()
            }),
        }
    }

    /// Per pixel, the noise floor its measurements are held to (radiometric
    /// units): `sigmas` standard deviations of what the pixel reads in a frame
    /// that sends it no light, the frame's sample less the reference's mean.
    /// That is its dark sample's noise ([`DarkNoise`], from the pixel's own
    /// dark level) and the reference's, at the longest exposure whose dark
    /// level leaves `sigmas` of that noise below saturation: where the
    /// projector's black saturates a pixel's long exposures, the merge takes
    /// its value from a shorter one. That exposure carries most of the
    /// merge's weight at the dark level, and every bracket that measures the
    /// pixel holds it (planned brackets keep the long end), so the floor is
    /// its noise alone: the shorter exposures of a full bracket 4x apart
    /// take 3% off the merge's noise, which the floor leaves as margin. The
    /// channel with the highest floor sets
    /// the pixel's (trackers compare a measurement's peak channel). A pixel
    /// that saturates at every exposure gets its shortest exposure's floor.
    pub fn pixel_floors(
        &self,
        sigmas: f32,
        gain: f32,
        response: &SensorResponse,
        params: &MergeParams,
    ) -> Vec<f32> {
        let top = response.lin(response.max_dn) - params.headroom_dn;
        let with_reference = (1.0 + 1.0 / self.noise.repeats.max(1) as f32).sqrt();
        let per_scale: Vec<f32> = self
            .exposures_us
            .iter()
            .map(|&e| sigmas * with_reference / (e as f32 * gain * response.radiometric_scale))
            .collect();
        let n = self.mean.first().map_or(0, |m| m.len());
        let mut out = vec![0.0f32; n];
        out.par_chunks_mut(MERGE_CHUNK)
            .enumerate()
            .for_each(|(i, out)| {
                for (j, o) in out.iter_mut().enumerate() {
                    let k = i * MERGE_CHUNK + j;
                    *o = (0..3)
                        .map(|c| {
                            let mut floor = f32::INFINITY;
                            for (e, mean) in self.mean.iter().enumerate() {
                                let m = mean[k][c];
                                let sigma = self.noise.variance(m).sqrt();
                                if e == 0 || m + sigmas * sigma < top {
                                    floor = floor.min(sigma * per_scale[e]);
                                }
                            }
                            floor
                        })
                        .fold(0.0, f32::max);
                }
            });
        out
    }
}

/// The variance of a merged measurement as a function of its value, per
/// pixel: what [`merge`]'s inverse-variance weights imply for a pixel whose
/// light is `v` (radiometric units) when every calibrated exposure was taken,
/// `1 / sum_e scale_e^2 / var_e(v)` over the exposures that do not saturate
/// (the shortest if all do), `var_e` the photon transfer line at the pixel's
/// dark level plus the signal, plus the dark reference's share. Trackers use
/// it to weigh a block's measurement against its children's (the
/// hierarchy's measurements of the same light, `docs/acquisition.md#levels`).
/// The pixel's dark level is kept as its longest exposure's (peak channel),
/// scaled down for shorter exposures above the sensor's bias.
#[derive(Clone, Debug, PartialEq)]
pub struct MeasurementNoise {
    /// Per exposure, shortest first: DN per radiometric unit, the
    /// exposure's share of the longest exposure's dark light, and
    /// `1 / scale^2`.
    scales: Vec<(f32, f32, f32)>,
    top: f32,
    noise: DarkNoise,
    /// A sample's dark variance with the reference's share added.
    with_reference: f32,
    bias: f32,
    /// Per pixel, its dark level above `bias` at the longest exposure (DN).
    dark: Vec<f32>,
}

impl MeasurementNoise {
    /// Pixel `k`'s variance (radiometric units^2) in each channel when it
    /// measures `v`: one pass over the exposures for the three channels,
    /// from the longest down. Each shorter exposure holds less information
    /// than the one before (a quarter for exposures 4x apart under shot
    /// noise, a sixteenth under read noise), so the sum stops once every
    /// channel's term is under 2% of its sum (at most 2% off; half the
    /// divisions of a six-exposure bracket at the dark level). A channel
    /// that saturates every exposure gets the shortest one's variance.
    #[inline]
    pub fn variances(&self, k: usize, v: Rgb) -> Rgb {
        let v = v.map(|x| x.max(0.0));
        let dark = self.dark[k];
        let at = |&(scale, share, inv_s2): &(f32, f32, f32), ch: usize| {
            let black = self.bias + dark * share;
            let var = self.noise.variance(black) * self.with_reference
                + self.noise.per_dn * scale * v[ch];
            (
                black + scale * v[ch] < self.top,
                var.max(MIN_VARIANCE) * inv_s2,
            )
        };
        let mut info = [0.0f32; 3];
        for e in self.scales.iter().rev() {
            let mut more = false;
            for ch in 0..3 {
                let (unsaturated, var) = at(e, ch);
                if unsaturated {
                    let term = 1.0 / var;
                    info[ch] += term;
                    more |= term >= 0.02 * info[ch];
                } else {
                    more = true;
                }
            }
            if !more {
                break;
            }
        }
        [0, 1, 2].map(|ch| match (info[ch] > 0.0, self.scales.first()) {
            (true, _) => 1.0 / info[ch],
            (false, Some(e)) => at(e, ch).1,
            (false, None) => f32::INFINITY,
        })
    }
}

/// How samples are weighted.
///
/// Every sample short of saturation enters the weighted mean, however close
/// to the dark level: until 2026-12-17 samples within a few sigmas of it got
/// no weight, so a pixel the frame did not light took its value from
/// whichever exposures' noise happened to be positive, and read noise above
/// its floor 30 to 100 times as often as Gaussian noise would. Until
/// 2026-12-18 the weights were Debevec and Malik's hat times exposure: at the
/// dark level every exposure weighed alike, and an unlit pixel's merge over
/// six exposures 4x apart had 1.84x the noise of its floor (now the inverse
/// variance, [`SampleSums`]).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct MergeParams {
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
    let shared = Shared {
        top: response.lin(response.max_dn) - params.headroom_dn,
        noise_offset: dark.noise.offset_dn2,
        noise_per_dn: dark.noise.per_dn,
        hat_share: response.hat_share(),
        per_half_max: 2.0 / response.lin(response.max_dn),
    };
    let inputs: Vec<Run> = frames
        .iter()
        .map(|f| {
            assert_eq!(f.data.len(), n, "frames of one bracket differ in size");
            let mean = dark.for_exposure(f.exposure_us).as_flattened();
            assert_eq!(mean.len(), 3 * n, "dark frame of another size");
            let scale = f.exposure_us as f32 * f.gain * response.radiometric_scale;
            Run {
                raw: f.data.as_flattened(),
                dark: mean,
                scale,
                per_scale: 1.0 / scale,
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
                            return merge_fused(kernel, &runs, &shared, response, out);
                        })+
                        _ => {}
                    }
                };
            }
            fused!(1 2 3 4 5 6 7 8);
            let runs: Vec<Run> = inputs.iter().map(|e| e.at(at, out.len())).collect();
            if shared.hat_share == 0.0 {
                merge_each::<false>(&runs, &shared, response, out)
            } else {
                merge_each::<true>(&runs, &shared, response, out)
            }
        });
}

/// The merge of a bracket too long for [`merge_fused`], sample by sample.
fn merge_each<const HAT: bool>(
    runs: &[Run],
    shared: &Shared,
    response: &SensorResponse,
    out: &mut [f32],
) {
    let mut z = vec![0.0f32; runs.len()];
    for (j, o) in out.iter_mut().enumerate() {
        for (z, r) in z.iter_mut().zip(runs) {
            *z = response.lin(r.raw[j]);
        }
        *o = merge_sample::<HAT>(runs, shared, &z, |e| runs[e].dark[j]);
    }
}

/// The merge of `N` exposures' runs of samples into `out`, each sample's
/// exposures one after the other with its sums in registers (so a sample's
/// bytes are read once and nothing else is), 8 or 16 samples at a time
/// with the vector instructions of `kernel`; [`SampleSums`] is the
/// arithmetic.
fn merge_fused<const N: usize>(
    kernel: Kernel,
    runs: &[Run; N],
    shared: &Shared,
    response: &SensorResponse,
    out: &mut [f32],
) {
    match kernel {
        Kernel::Plain => merge_fused_any(runs, shared, response, out),
        // SAFETY (both): `Kernel::available` lists a kernel only where the
        // CPU has its instructions.
        #[cfg(target_arch = "x86_64")]
        Kernel::Avx2 => unsafe { merge_fused_avx2(runs, shared, response, out) },
        #[cfg(target_arch = "x86_64")]
        Kernel::Avx512 => unsafe { merge_fused_avx512(runs, shared, response, out) },
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn merge_fused_avx2<const N: usize>(
    runs: &[Run; N],
    shared: &Shared,
    response: &SensorResponse,
    out: &mut [f32],
) {
    merge_fused_any(runs, shared, response, out)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512vl,avx2")]
unsafe fn merge_fused_avx512<const N: usize>(
    runs: &[Run; N],
    shared: &Shared,
    response: &SensorResponse,
    out: &mut [f32],
) {
    merge_fused_any(runs, shared, response, out)
}

#[inline(always)]
fn merge_fused_any<const N: usize>(
    runs: &[Run; N],
    shared: &Shared,
    response: &SensorResponse,
    out: &mut [f32],
) {
    // A linear sensor's samples are their DN and take no hat.
    if response.linearise.is_empty() && shared.hat_share == 0.0 {
        fused_samples::<N, false>(runs, shared, f32::from, out)
    } else {
        fused_samples::<N, true>(runs, shared, |z| response.lin(z), out)
    }
}

#[inline(always)]
fn fused_samples<const N: usize, const HAT: bool>(
    runs: &[Run; N],
    shared: &Shared,
    lin: impl Fn(u16) -> f32,
    out: &mut [f32],
) {
    let len = out.len();
    let raw: [&[u16]; N] = std::array::from_fn(|e| &runs[e].raw[..len]);
    let dark: [&[f32]; N] = std::array::from_fn(|e| &runs[e].dark[..len]);
    for j in 0..len {
        let z: [f32; N] = std::array::from_fn(|e| lin(raw[e][j]));
        out[j] = merge_sample::<HAT>(runs, shared, &z, |e| dark[e][j]);
    }
}

/// One sample's merge from its exposures' runs, linear DN `z` and dark
/// levels `d(e)` (one of each per run): the light its weights take the
/// shot noise at ([`light`]), then the inverse-variance sums
/// ([`SampleSums`], with the hat where `HAT`; without, where the bracket's
/// `hat_share` is 0, it would be exactly 1), then the weighted mean or,
/// where no exposure has weight, the [`fallback`].
#[inline(always)]
fn merge_sample<const HAT: bool>(
    runs: &[Run],
    shared: &Shared,
    z: &[f32],
    d: impl Fn(usize) -> f32,
) -> f32 {
    let black = d(0);
    let light = light(runs, shared.top, z, black);
    let line = shared.noise_line(black, light);
    let mut sums = SampleSums::default();
    for e in 0..runs.len() {
        sums.add::<HAT>(&runs[e], shared, &line, z[e], d(e));
    }
    sums.value(fallback(&runs[0], shared.top, z[0], black))
}

/// The light a sample's exposures see, signal and the projector black's
/// alike, from its longest unsaturated exposure (the last, shortest
/// first) over the black (the first exposure's dark level: the sensor's
/// black and next to none of the projector black's light), in
/// radiometric units, 0 below the black or where every exposure is
/// saturated. Neither the light nor the black comes from the dark mean of
/// a longer exposure: weights that did moved with the means' errors,
/// which are in the values too, and biased dim pixels by 0.4 electrons at
/// 64 ms with 2 dark repeats (amplified by the ratio of exposures in the
/// short ones). Without a branch, so that the loops over samples
/// vectorise.
#[inline(always)]
fn light(runs: &[Run], top: f32, z: &[f32], black: f32) -> f32 {
    let (mut low_z, mut low_per_scale) = (0.0f32, 0.0f32);
    for e in 0..runs.len() {
        let saturated = z[e] >= top;
        low_z = if saturated { low_z } else { z[e] };
        low_per_scale = if saturated {
            low_per_scale
        } else {
            runs[e].per_scale
        };
    }
    (low_z - black).max(0.0) * low_per_scale
}

/// The value of a sample no exposure of which has weight: its first
/// (shortest) exposure's where that is saturated (so is every exposure),
/// else 0 (samples at the ends of a recovered curve, whose hat is 0).
#[inline(always)]
fn fallback(first: &Run, top: f32, z: f32, d: f32) -> f32 {
    if z >= top {
        (z - d) * first.per_scale
    } else {
        0.0
    }
}

/// The noise line's variance at the DN each exposure of one sample reads
/// of its light, `black + scale x light`, as `at_black + per_scale_dn x
/// scale`: two operations per exposure (the exact line,
/// [`DarkNoise::variance`], takes four; the two differ by rounding).
#[derive(Clone, Copy)]
struct NoiseLine {
    at_black: f32,
    per_scale_dn: f32,
}

impl Shared {
    #[inline(always)]
    fn noise_line(&self, black: f32, light: f32) -> NoiseLine {
        NoiseLine {
            at_black: self.noise_offset + self.noise_per_dn * black,
            per_scale_dn: self.noise_per_dn * light,
        }
    }
}

/// One sample's inverse-variance sums over its bracket: each unsaturated
/// exposure's value `(z - d) / scale` weighs `scale^2 / var`, `var` the
/// noise line's variance ([`NoiseLine`]) at the DN the exposure reads of
/// the sample's [`light`], times the hat of a recovered curve
/// ([`SensorResponse::hat_share`]). Kept as `num += w (z - d)`,
/// `den += w scale` with `w = scale / var x hat`, 0 where saturated.
#[derive(Clone, Copy, Default)]
struct SampleSums {
    num: f32,
    den: f32,
}

impl SampleSums {
    /// Adds the exposure `run`'s sample, `z` linear DN over the dark level `d`.
    /// Rust never fuses a multiply and an add, so vector and scalar code give
    /// the same bits.
    #[inline(always)]
    fn add<const HAT: bool>(
        &mut self,
        run: &Run,
        shared: &Shared,
        line: &NoiseLine,
        z: f32,
        d: f32,
    ) {
        let scale = run.scale;
        let var = (line.at_black + line.per_scale_dn * scale).max(MIN_VARIANCE);
        let w = if HAT {
            let hat = 1.0 - shared.hat_share * (z * shared.per_half_max - 1.0).abs();
            scale / var * hat
        } else {
            scale / var
        };
        let w = if z < shared.top { w } else { 0.0 };
        self.num += w * (z - d);
        self.den += w * scale;
    }

    /// The weighted mean; where no exposure has weight, `fallback`.
    #[inline(always)]
    fn value(&self, fallback: f32) -> f32 {
        if self.den > 0.0 {
            self.num / self.den
        } else {
            fallback
        }
    }
}

/// The variance of rounding to whole DN, the least any sample has.
const MIN_VARIANCE: f32 = 1.0 / 12.0;

/// One exposure's samples (R, G, B of each pixel, of the frame or of a run
/// of it), and its scale.
#[derive(Clone, Copy)]
struct Run<'a> {
    raw: &'a [u16],
    dark: &'a [f32],
    /// Radiometric units to DN: exposure x gain x the sensor's scale.
    scale: f32,
    /// `1 / scale`.
    per_scale: f32,
}

/// What every exposure of a bracket compares its samples with, held once
/// (not per exposure: with 4 exposures, 28 loop constants had spilled out of
/// AVX2's 16 registers, where 8 of [`Run`] and these 5 are left).
#[derive(Clone, Copy)]
struct Shared {
    /// Linear DN from which a sample counts as saturated.
    top: f32,
    /// The dark reference's noise line ([`DarkNoise`]).
    noise_offset: f32,
    noise_per_dn: f32,
    /// [`SensorResponse::hat_share`], and 2 over the linear DN of `max_dn`.
    hat_share: f32,
    per_half_max: f32,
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
            noise: DarkNoise::QUANTISATION,
        };
        let params = MergeParams { headroom_dn: 20.0 };
        // Radiance 5: 100us -> 64 + 1000, 400us -> 64 + 4000 (near top), 1600us saturated.
        let frames = [frame(100, 1064), frame(400, 4064), frame(1600, 4095)];
        let v = merge(&frames, &dark, &resp, &params);
        // 4064 is within 20 DN of the top: excluded. Only the first sample counts.
        assert!((v[0][0] - 5.0).abs() < 1e-4, "{:?}", v[0]);
        // A dim value, with a noise line of 4 DN^2 + 0.5 DN^2 per DN: every
        // exposure enters, weighted by scale^2 over its variance at the
        // light the longest exposure reads over the first one's black (32 DN
        // / 3200 = 0.01): 66, 72 and 96
        // DN expected, variances 37, 40 and 52 DN^2. In `num / den` form,
        // w = scale / variance: (200/37 x 1 + 800/40 x 4 + 3200/52 x 32) /
        // (200/37 x 200 + 800/40 x 800 + 3200/52 x 3200).
        let dark = DarkReference {
            noise: DarkNoise {
                offset_dn2: 4.0,
                per_dn: 0.5,
                repeats: 2,
            },
            ..dark
        };
        let frames = [frame(100, 65), frame(400, 68), frame(1600, 64 + 32)];
        let v = merge(&frames, &dark, &resp, &params);
        let (w0, w1, w2) = (200.0 / 37.0, 800.0 / 40.0, 3200.0 / 52.0);
        let want = (w0 + w1 * 4.0 + w2 * 32.0) / (w0 * 200.0 + w1 * 800.0 + w2 * 3200.0);
        assert!(
            (v[0][0] / want - 1.0).abs() < 1e-6,
            "{:?}, want {want}",
            v[0]
        );
        // Dark noise on both sides of the dark level averages out instead of
        // taking the positive samples alone: -2, +1 and -1 DN. The longest
        // exposure reads below the black, so every sample's variance is the line's
        // at 64 DN (36 DN^2): weights in proportion to scale^2, as for pure
        // read noise.
        let frames = [frame(100, 62), frame(400, 65), frame(1600, 63)];
        let v = merge(&frames, &dark, &resp, &params);
        let want =
            (200.0 * -2.0 + 800.0 + -3200.0) / (200.0f32 * 200.0 + 800.0 * 800.0 + 3200.0 * 3200.0);
        assert!(
            (v[0][0] / want - 1.0).abs() < 1e-6,
            "{:?}, want {want}",
            v[0]
        );
    }

    /// A pixel's floor by hand: 4 sigmas of 2 DN, times sqrt(1 + 1/2) for a
    /// reference of two repeats, over exposure x gain x scale, at the
    /// longest exposure its dark level leaves 4 sigmas below saturation
    /// (4095 - 20 DN headroom): 1000 us for pixel 0; pixel 1's black sits at
    /// 4070 DN there, so 10 us; pixel 2 saturates at both and takes 10 us.
    #[test]
    fn a_pixels_floor_is_at_its_longest_exposure_short_of_saturation() {
        let resp = SensorResponse {
            max_dn: 4095,
            radiometric_scale: 0.5,
            linearise: vec![],
        };
        let dark = DarkReference {
            exposures_us: vec![10, 1000],
            mean: vec![
                vec![[64.0; 3], [80.0, 64.0, 64.0], [4090.0; 3]],
                vec![[64.0; 3], [4070.0, 64.0, 64.0], [4095.0; 3]],
            ],
            noise_dn: 2.0,
            noise: DarkNoise {
                offset_dn2: 4.0,
                per_dn: 0.0,
                repeats: 2,
            },
        };
        let params = MergeParams { headroom_dn: 20.0 };
        let floors = dark.pixel_floors(4.0, 2.0, &resp, &params);
        let k = 4.0 * 2.0 * 1.5f32.sqrt() / (2.0 * 0.5);
        let want = [k / 1000.0, k / 10.0, k / 10.0];
        for (f, w) in floors.iter().zip(want) {
            assert!((f / w - 1.0).abs() < 1e-6, "{floors:?}, want {want:?}");
        }
    }

    /// The merge as its definition reads, one sample at a time, and the
    /// largest magnitude of the values it weighs (what the rounding of its
    /// weights can move the mean by a fraction of).
    fn merge_one_at_a_time(
        frames: &[RawFrame],
        dark: &DarkReference,
        response: &SensorResponse,
        params: &MergeParams,
    ) -> Vec<([f32; 3], [f32; 3])> {
        let top = response.lin(response.max_dn) - params.headroom_dn;
        (0..frames[0].data.len())
            .map(|k| {
                let (mut out, mut magnitude) = ([0.0f32; 3], [0.0f32; 3]);
                for c in 0..3 {
                    let sample = |f: &RawFrame| {
                        let scale = f.exposure_us as f32 * f.gain * response.radiometric_scale;
                        let z = response.lin(f.data[k][c]);
                        let d = dark.for_exposure(f.exposure_us)[k][c];
                        (scale, z, d)
                    };
                    // The first exposure's dark level (the black) and the
                    // longest unsaturated exposure's DN (reciprocals taken
                    // once, as the merge does).
                    let (scale0, z0, black) = sample(&frames[0]);
                    let mut low = (0.0f32, 0.0f32);
                    for f in frames {
                        let (scale, z, _) = sample(f);
                        if z < top {
                            low = (z, 1.0 / scale);
                        }
                    }
                    // The light the exposures see (a sample saturated in
                    // every exposure has no weights to take it for).
                    let light = (low.0 - black).max(0.0) * low.1;
                    let (mut num, mut den) = (0.0f32, 0.0f32);
                    for f in frames {
                        let (scale, z, d) = sample(f);
                        if z < top {
                            let var = dark.noise.variance(black + scale * light);
                            // The hat over the linear range, for a recovered curve.
                            let hat = if response.linearise.is_empty() {
                                1.0
                            } else {
                                1.0 - (z * (2.0 / response.lin(response.max_dn)) - 1.0).abs()
                            };
                            let w = scale / var * hat;
                            num += w * (z - d);
                            den += w * scale;
                            magnitude[c] = magnitude[c].max(((z - d) / scale).abs());
                        }
                    }
                    out[c] = if den > 0.0 {
                        num / den
                    } else if z0 >= top {
                        // The first exposure saturated (in a bracket in
                        // order, so is every one): its value.
                        (z0 - black) * (1.0 / scale0)
                    } else {
                        0.0
                    };
                }
                (out, magnitude)
            })
            .collect()
    }

    /// The vectorised merge equals the definition, over samples at 0 DN,
    /// near the dark level, saturated, in between, and every mix of them
    /// across a bracket (in any order), for a linear and a non-linear
    /// sensor, and over more pixels than one task takes: within the
    /// rounding of its weights' variance (taken in two operations per
    /// exposure, [`NoiseLine`]), and every kernel with the same bits.
    #[test]
    fn merge_equals_its_definition_sample_by_sample() {
        // Brackets of 1 to 8 exposures take the fused pass, longer ones the
        // per-sample sums.
        let bits = |m: &[Vec<Rgb>]| -> Vec<u32> {
            m.iter().flatten().flatten().map(|v| v.to_bits()).collect()
        };
        for count in [1, 3, 4, 8, 9] {
            // The plain kernel first, the others against its bits.
            let kernels = Kernel::available();
            assert_eq!(kernels[0], Kernel::Plain);
            let plain = bits(&merge_of_a_bracket_equals_its_definition(kernels[0], count));
            for &kernel in &kernels[1..] {
                let merged = merge_of_a_bracket_equals_its_definition(kernel, count);
                assert!(
                    bits(&merged) == plain,
                    "{kernel:?} and the plain kernel differ, {count} exposures"
                );
            }
        }
    }

    fn merge_of_a_bracket_equals_its_definition(kernel: Kernel, count: usize) -> Vec<Vec<Rgb>> {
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
            // At the darkest blacks (60 DN) the line is under a twelfth of a
            // DN^2, where the variance takes its least; at 68 DN it is 2.1.
            noise: DarkNoise {
                offset_dn2: -21.0,
                per_dn: 0.34,
                repeats: 2,
            },
        };
        // Per sample: two fifths uniform over the whole range in every
        // exposure (some saturate, some are dark), a fifth saturated in every
        // exposure (only the fallback decides the value: the first
        // exposure's, the shortest of a bracket in order), a fifth at 0 DN
        // in every one (below the dark level: no light), a fifth near the
        // dark level.
        let modes: Vec<u32> = (0..3 * n).map(|_| (rng.uniform() * 5.0) as u32).collect();
        let frames: Vec<RawFrame> = exposures
            .iter()
            .map(|&exposure_us| RawFrame {
                exposure_us,
                gain: 1.5,
                data: (0..n)
                    .map(|k| {
                        [0, 1, 2].map(|c| match modes[3 * k + c] {
                            2 => 4085 + (rng.uniform() * 10.0) as u16,
                            3 => 0,
                            4 => 50 + (rng.uniform() * 20.0) as u16,
                            _ => (rng.uniform() * 4096.0).min(4095.0) as u16,
                        })
                    })
                    .collect(),
            })
            .collect();
        let params = MergeParams { headroom_dn: 16.0 };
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
        let mut merged = vec![];
        for response in [&linear, &gamma] {
            let mut fast = vec![[0.0f32; 3]; n];
            merge_with(kernel, &frames, &dark, response, &params, &mut fast);
            let slow = merge_one_at_a_time(&frames, &dark, response, &params);
            // Only the rounding of the variance differs: a few units in the
            // last place of its terms (up to 23 DN^2 here, 68 DN x 0.34),
            // which near the least variance (1/12 DN^2) is up to 1e-4 of a
            // weight, and the mean moves by at most that fraction of the
            // values it weighs. On this input the largest difference is
            // 1.8e-6 of them, so 1e-5 holds with room (another input may
            // need up to 1e-4); a 0.1% error in the black's term of the line
            // fails 15% of the samples.
            let mismatches: Vec<_> = fast
                .iter()
                .flatten()
                .zip(slow.iter().flat_map(|(v, m)| v.iter().zip(m)))
                .filter(|(a, (b, m))| (*a - *b).abs() > 1e-5 * m.max(b.abs()))
                .collect();
            assert!(
                mismatches.is_empty(),
                "{} of {} samples, {count} exposures, {kernel:?}, the first: {:?}",
                mismatches.len(),
                3 * n,
                mismatches[0]
            );
            // Every branch of the definition was taken.
            let top = response.lin(4095) - params.headroom_dn;
            let all = frames.iter().flat_map(|f| f.data.iter().flatten());
            assert!(all.clone().any(|&z| response.lin(z) >= top));
            assert!(all.clone().any(|&z| z == 0));
            merged.push(fast);
        }
        merged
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

/// The dark noise line and the per-pixel floors, against the sensor model
/// that made the frames.
#[cfg(test)]
mod floor_tests {
    use super::*;
    use crate::sim::{Rng, SensorModel};

    const EXPOSURES: [u32; 4] = [1000, 4000, 16000, 64000];
    /// Six exposures 4x apart, as the 4-camera rig's calibrated bracket.
    const SIX: [u32; 6] = [62, 250, 1000, 4000, 16000, 64000];

    /// `n` pixels whose black-projector light ramps from 0 to `top`, the
    /// bracket of [`EXPOSURES`] taken `repeats` times from noise stream `stream`.
    fn brackets(
        sensor: &SensorModel,
        radiance: &[Rgb],
        repeats: u64,
        stream: u64,
    ) -> Vec<Vec<RawFrame>> {
        brackets_of(&EXPOSURES, sensor, radiance, repeats, stream)
    }

    fn brackets_of(
        exposures: &[u32],
        sensor: &SensorModel,
        radiance: &[Rgb],
        repeats: u64,
        stream: u64,
    ) -> Vec<Vec<RawFrame>> {
        (0..repeats)
            .map(|r| {
                exposures
                    .iter()
                    .enumerate()
                    .map(|(e, &t)| {
                        sensor.expose(radiance, t, 1.0, Rng::derive(7, stream, r * 16 + e as u64))
                    })
                    .collect()
            })
            .collect()
    }

    fn ramp(n: usize, top: f32) -> Vec<Rgb> {
        (0..n).map(|k| [top * k as f32 / n as f32; 3]).collect()
    }

    /// `per_level` pixels at each level of `electrons` (at 64 ms) over a
    /// black that ramps to 0.002: the black, each pixel's signal, and both.
    fn lit_levels(
        sensor: &SensorModel,
        electrons: &[f32],
        per_level: usize,
    ) -> (Vec<Rgb>, Vec<f32>, Vec<Rgb>) {
        let n = per_level * electrons.len();
        let black = ramp(n, 0.002);
        let signal: Vec<f32> = (0..n)
            .map(|k| electrons[k / per_level] / (64000.0 * sensor.sensitivity))
            .collect();
        let lit = black
            .iter()
            .zip(&signal)
            .map(|(b, s)| b.map(|b| b + s))
            .collect();
        (black, signal, lit)
    }

    /// The fitted line is the sensor's: its slope the DN per electron, its
    /// value at the black level the read noise and a twelfth of a DN.
    #[test]
    fn dark_noise_is_the_sensors_photon_transfer_line() {
        let sensor = SensorModel::default();
        let response = sensor.response();
        let dark =
            DarkReference::from_frames(&brackets(&sensor, &ramp(20_000, 0.2), 2, 1), &response);
        let conv = sensor.conversion();
        assert!(
            (dark.noise.per_dn / conv - 1.0).abs() < 0.02,
            "slope {} DN per DN, the sensor's DN per electron {conv}",
            dark.noise.per_dn
        );
        let at_black = dark.noise.variance(sensor.black_level_dn);
        let want = sensor.read_noise_dn.powi(2) + 1.0 / 12.0;
        assert!(
            (at_black - want).abs() < 0.35,
            "variance at black {at_black}, want {want}"
        );
        assert_eq!(dark.noise.repeats, 2);
        // One repeat measures no noise: quantisation alone.
        let one = DarkReference::from_frames(&brackets(&sensor, &ramp(1000, 0.2), 1, 1), &response);
        assert_eq!(one.noise, DarkNoise::QUANTISATION);
    }

    /// Pixels no light reaches, over a bracket of six exposures 4x apart:
    /// their merged readings have the noise their floors are computed from
    /// (the longest exposure's and the reference's, less the 3% the five
    /// shorter exposures take off it) and no bias. The hat-weighted merge
    /// until 2026-12-18 weighed every exposure alike at the dark level and
    /// read 1.84x that noise, so a floor of 5 sigmas was 2.7 of its sigmas.
    #[test]
    fn an_unlit_pixels_merge_has_the_noise_its_floor_assumes() {
        let sensor = SensorModel::default();
        let response = sensor.response();
        let exposures = SIX;
        let n = 4000;
        let black = vec![[0.0f32; 3]; n];
        let repeats = 4;
        let dark = DarkReference::from_frames(
            &brackets_of(&exposures, &sensor, &black, repeats, 1),
            &response,
        );
        let params = MergeParams { headroom_dn: 8.0 };
        // One sigma of each pixel's reading.
        let sigma = dark.pixel_floors(1.0, 1.0, &response, &params);
        let (mut sum, mut squares, mut count) = (0.0f64, 0.0f64, 0usize);
        for f in 0..20 {
            let frame = &brackets_of(&exposures, &sensor, &black, 1, 100 + f)[0];
            for (v, s) in merge(frame, &dark, &response, &params).iter().zip(&sigma) {
                for c in v {
                    let x = (c / s) as f64;
                    sum += x;
                    squares += x * x;
                    count += 1;
                }
            }
        }
        let mean = sum / count as f64;
        let rms = (squares / count as f64).sqrt();
        eprintln!(
            "unlit pixels over 6 exposures: mean {mean}, RMS {rms} sigmas of the floor's noise"
        );
        // Alone, the longest exposure would read 1 sigma; with the five
        // shorter ones, 1 / sqrt(1 + 1/16 + 1/256 + ...) = 0.968.
        assert!(
            (0.94..1.0).contains(&rms),
            "merged RMS {rms} sigmas of the floor's noise (want 0.968)"
        );
        // Reference errors are one per pixel: 12,000 draws of 0.45 sigma.
        assert!(mean.abs() < 0.02, "merged mean {mean} sigmas");
    }

    /// The variance model trackers weigh levels by ([`MeasurementNoise`]) is
    /// the merge's: from a few electrons at 64 ms (read noise and the
    /// black's shot noise) to past saturating it (the shorter exposures carry
    /// the value), the merged values' variance over fresh dark references and
    /// frames is the model's at the pixel's light, within 10%.
    #[test]
    fn the_measurement_noise_model_is_the_merges_variance() {
        let sensor = SensorModel::default();
        let response = sensor.response();
        let per_level = 1000;
        let electrons = [2.0f32, 50.0, 3000.0, 30000.0];
        let (black, signal, lit) = lit_levels(&sensor, &electrons, per_level);
        let params = MergeParams { headroom_dn: 8.0 };
        let (mut measured, mut model) = (vec![0.0f64; 4], vec![0.0f64; 4]);
        let draws = 30;
        for d in 0..draws {
            let dark = DarkReference::from_frames(
                &brackets_of(&SIX, &sensor, &black, 2, 1000 + d),
                &response,
            );
            let noise = dark.measurement_noise(1.0, &response, &params);
            let frame = &brackets_of(&SIX, &sensor, &lit, 1, 2000 + d)[0];
            for (k, v) in merge(frame, &dark, &response, &params).iter().enumerate() {
                let l = k / per_level;
                let e = (v[0] - signal[k]) as f64;
                measured[l] += e * e;
                let one = noise.variances(k, [signal[k]; 3])[0];
                // A dimmer channel beside it changes its variance by no more
                // than the stopping rule's last terms.
                let three = noise.variances(k, [signal[k], 0.5 * signal[k], signal[k]]);
                assert!((three[0] - one).abs() <= 1e-6 * one && three[0] == three[2]);
                model[l] += one as f64;
            }
        }
        for (l, e) in electrons.iter().enumerate() {
            let ratio = measured[l] / model[l];
            eprintln!("{e} electrons at 64 ms: merged variance / model {ratio:.3}");
            assert!((ratio - 1.0).abs() < 0.1, "{e} electrons: ratio {ratio}");
        }
    }

    /// Lit pixels over a bracket of six exposures, from a few electrons in
    /// the longest (read noise dominates) to saturating it (shot noise
    /// does, and the shorter exposures carry the value), over a black that
    /// sends some light: at every level the merge's mean is the radiance,
    /// within 4 standard errors. Weights that took the variance at each
    /// exposure's own dark mean biased the dim levels by 0.4 to 0.5
    /// electrons at 64 ms (2 dark repeats, as here): the mean's error is in
    /// the value too.
    ///
    /// Where the longest exposure reads within about 2 sigmas of saturation
    /// a sample is dropped by its own value, and the kept ones read low: the
    /// mean is 0.1% low there (the hat-weighted merge's was 0.085%), held
    /// to 0.2%.
    #[test]
    fn the_merge_is_unbiased_from_read_noise_to_saturation() {
        let sensor = SensorModel::default();
        let response = sensor.response();
        let exposures = SIX;
        let per_level = 16000;
        // Electrons at 64 ms; 11000 is the level near its saturation.
        let electrons = [2.0f32, 10.0, 50.0, 300.0, 3000.0, 11000.0, 40000.0];
        let near_saturation = 5;
        let (black, signal, lit) = lit_levels(&sensor, &electrons, per_level);
        let repeats = 2;
        let dark = DarkReference::from_frames(
            &brackets_of(&exposures, &sensor, &black, repeats, 1),
            &response,
        );
        assert!(
            dark.noise.per_dn > 0.0,
            "the black too dim to measure shot noise"
        );
        let params = MergeParams { headroom_dn: 8.0 };
        let frames = 40;
        let mut err = vec![(0.0f64, 0.0f64, 0usize); electrons.len()];
        for f in 0..frames {
            let frame = &brackets_of(&exposures, &sensor, &lit, 1, 100 + f)[0];
            for (k, v) in merge(frame, &dark, &response, &params).iter().enumerate() {
                let e = &mut err[k / per_level];
                for c in v {
                    let x = (c / signal[k] - 1.0) as f64;
                    e.0 += x;
                    e.1 += x * x;
                    e.2 += 1;
                }
            }
        }
        // A pixel's reference error is in all its frames: its share of the
        // standard error, at the longest exposure the level does not
        // saturate.
        let top = response.max_dn as f32 - params.headroom_dn;
        let reference_error = |level: usize| {
            let pixels = level * per_level..(level + 1) * per_level;
            let (mut e, mut var) = (0, 0.0f64);
            for (i, &t) in exposures.iter().enumerate() {
                let scale = t as f32 * response.radiometric_scale;
                let brightest = dark.mean[i][pixels.end - 1][0] + scale * signal[pixels.start];
                if brightest < top {
                    e = i;
                }
            }
            for k in pixels.clone() {
                var += (dark.noise.variance(dark.mean[e][k][0]) / repeats as f32) as f64;
            }
            let scale = exposures[e] as f32 * response.radiometric_scale * signal[pixels.start];
            (var / per_level as f64).sqrt() / scale as f64 / (3.0 * per_level as f64).sqrt()
        };
        let mut biased = Vec::new();
        for (level, (sum, squares, count)) in err.into_iter().enumerate() {
            let mean = sum / count as f64;
            let sem = ((squares / count as f64 - mean * mean) / count as f64).sqrt();
            let se = sem.hypot(reference_error(level));
            let e = electrons[level];
            eprintln!("{e} electrons at 64 ms: relative bias {mean:.2e}, standard error {se:.2e}");
            let bound = if level == near_saturation {
                2e-3
            } else {
                4.0 * se
            };
            if mean.abs() >= bound {
                biased.push((e, mean, bound));
            }
        }
        assert!(
            biased.is_empty(),
            "(electrons at 64 ms, relative bias, bound): {biased:?}"
        );
    }

    /// In frames that send them no light, pixels read above their floor about
    /// as often as `sigmas` sigmas of noise allow, however much light the
    /// projector's black sends them; a floor from the read noise alone lets
    /// the black's shot noise through wherever it dominates.
    #[test]
    fn pixels_read_noise_above_their_floor_rarely_however_bright_the_black() {
        let sensor = SensorModel::default();
        let response = sensor.response();
        // 0 to 0.2 of black light: the brightest saturate at 16 and 64 ms
        // on the black alone, as a coarse camera's pixels do at 0.2% black.
        let n = 8000;
        let radiance = ramp(n, 0.2);
        let dark = DarkReference::from_frames(&brackets(&sensor, &radiance, 2, 1), &response);
        let sigmas = 4.0;
        let params = MergeParams { headroom_dn: 8.0 };
        let floors = dark.pixel_floors(sigmas, 1.0, &response, &params);
        // One floor for every pixel, from the dark frames' RMS noise at the
        // longest exposure (the project's until 2026-12-17).
        let uniform = sigmas * dark.noise_dn.max(0.29) / (64000.0 * response.radiometric_scale);
        let frames = 40;
        let (mut over, mut over_uniform) = ([0usize; 2], [0usize; 2]);
        for f in 0..frames {
            let v = merge(
                &brackets(&sensor, &radiance, 1, 100 + f)[0],
                &dark,
                &response,
                &params,
            );
            for (k, v) in v.iter().enumerate() {
                let half = (2 * k / n).min(1);
                let p = v[0].max(v[1]).max(v[2]);
                over[half] += (p >= floors[k]) as usize;
                over_uniform[half] += (p >= uniform) as usize;
            }
        }
        let tries = (frames as usize * n / 2) as f64;
        let rate = over.map(|o| o as f64 / tries);
        let rate_uniform = over_uniform.map(|o| o as f64 / tries);
        eprintln!("floors {}..{} (uniform {uniform}); above: per pixel {rate:?}, uniform {rate_uniform:?}", floors[0], floors[n - 1]);
        for r in rate {
            // 4 sigmas of Gaussian noise: 3.2e-5 (the merge's choice of
            // samples had made it 1.9e-2 to 3.2e-2 here).
            assert!(
                r < 5e-4,
                "{rate:?} of dark readings above the pixels' floors"
            );
        }
        assert!(
            rate_uniform[1] > 0.05,
            "{rate_uniform:?}: the test's black is too dim to matter"
        );
    }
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
