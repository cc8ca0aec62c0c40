//! The sensor model of a simulated camera and the simulated camera itself: it
//! renders its view of the scene for the pattern the projector shows (with the
//! projector's dark level), then exposes it through the sensor model.
//!
//! Sensor model: electrons = radiance x exposure x sensitivity, with photon shot
//! noise (Gaussian approximation of Poisson); DN = black + gain x conversion x
//! electrons + read noise; quantised to `bits` and clipped (saturation). The two
//! noises are independent Gaussians, drawn as one with their summed variance. Seeded:
//! the noise of an exposure depends only on (seed, camera, exposure sequence
//! number), never on thread scheduling.

use super::render::Light;
use super::rng::{Normals, Rng};
use super::scene::SimScene;
use crate::acquisition::Rgb;
use crate::hdr::{RawFrame, SensorResponse};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::sync::Arc;

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SensorModel {
    pub bits: u8,
    pub black_level_dn: f32,
    pub read_noise_dn: f32,
    pub full_well_e: f32,
    /// Electrons per unit of scene radiance per microsecond.
    pub sensitivity: f32,
    /// Photon shot noise on or off (off only for noise-free unit tests).
    pub shot_noise: bool,
    /// Response curve: DN above black = full range x (linear fraction)^(1/gamma).
    /// 1 is a linear sensor; other values need `capture.response = "recover"`.
    pub gamma: f32,
}

impl Default for SensorModel {
    fn default() -> Self {
        SensorModel {
            bits: 12,
            black_level_dn: 64.0,
            read_noise_dn: 1.5,
            full_well_e: 12000.0,
            sensitivity: 8.0,
            shot_noise: true,
            gamma: 1.0,
        }
    }
}

impl SensorModel {
    pub fn max_dn(&self) -> u16 {
        ((1u32 << self.bits) - 1) as u16
    }

    /// DN per electron at unity gain: full well maps to the top of the range.
    pub fn conversion(&self) -> f32 {
        (self.max_dn() as f32 - self.black_level_dn) / self.full_well_e
    }

    pub fn response(&self) -> SensorResponse {
        SensorResponse {
            max_dn: self.max_dn(),
            radiometric_scale: self.conversion() * self.sensitivity,
            linearise: Vec::new(),
        }
    }

    pub fn validate(&self) -> Result<(), String> {
        if !(8..=16).contains(&self.bits) {
            return Err(format!("sensor bits {} must be 8..=16", self.bits));
        }
        if !(self.full_well_e > 0.0 && self.sensitivity > 0.0 && self.read_noise_dn >= 0.0) {
            return Err(
                "sensor full_well_e and sensitivity must be positive, read_noise_dn >= 0".into(),
            );
        }
        if !(0.2..=5.0).contains(&self.gamma) {
            return Err(format!("sensor gamma {} must be in [0.2, 5]", self.gamma));
        }
        if !(self.black_level_dn >= 0.0 && self.black_level_dn < self.max_dn() as f32 / 2.0) {
            return Err(format!(
                "sensor black_level_dn {} out of range",
                self.black_level_dn
            ));
        }
        Ok(())
    }

    /// One exposure of a radiance image.
    pub fn expose(&self, radiance: &[Rgb], exposure_us: u32, gain: f32, noise: Rng) -> RawFrame {
        let conv = self.conversion() * gain;
        let max = self.max_dn() as f32;
        const CHUNK: usize = 8192;
        let mut data = vec![[0u16; 3]; radiance.len()];
        // Shot and read noise are independent Gaussians, drawn as one of their
        // summed variance (in DN^2: conv^2 e + read^2).
        let read_var = self.read_noise_dn * self.read_noise_dn;
        let shot_var = if self.shot_noise { conv * conv } else { 0.0 };
        let per_us = exposure_us as f32 * self.sensitivity;
        let well = self.full_well_e * 4.0;
        data.par_chunks_mut(CHUNK).enumerate().for_each(|(c, out)| {
            let mut rng = noise.clone();
            let mut z = Normals::new(Rng::derive(rng.next_u64(), c as u64, 0));
            for (i, o) in out.iter_mut().enumerate() {
                let r = radiance[c * CHUNK + i];
                for ch in 0..3 {
                    let e = (r[ch].max(0.0) * per_us).min(well);
                    let sigma = (shot_var * e + read_var).sqrt();
                    let mut dn = self.black_level_dn + conv * e + sigma * z.draw();
                    if self.gamma != 1.0 && dn > self.black_level_dn {
                        let range = max - self.black_level_dn;
                        let frac = ((dn - self.black_level_dn) / range).min(1.0);
                        dn = self.black_level_dn + range * frac.powf(1.0 / self.gamma);
                    }
                    // Rounded to the nearest DN (`f32::round` is a libm call here).
                    o[ch] = (dn.clamp(0.0, max) + 0.5) as u16;
                }
            }
        });
        RawFrame {
            exposure_us,
            gain,
            data,
        }
    }
}

/// All simulated cameras of a rig looking at one scene.
pub struct SimCamera {
    pub scene: Arc<SimScene>,
    pub camera: usize,
    pub sensor: SensorModel,
    pub seed: u64,
    /// Noise stream of this camera (its rig camera index).
    pub noise_stream: u64,
}

impl SimCamera {
    pub fn new(scene: Arc<SimScene>, camera: usize, sensor: SensorModel, seed: u64) -> Self {
        SimCamera {
            scene,
            camera,
            sensor,
            seed,
            noise_stream: camera as u64,
        }
    }

    /// Rig camera `rig_index` of a capture with scene seed `scene_seed`, which is
    /// camera `camera` of `scene` (a scene may hold only some of the rig's
    /// cameras, as on a node agent). Every process seeds a camera's noise the
    /// same way, so the in-process and the networked capture see equal frames.
    pub fn for_rig(
        scene: Arc<SimScene>,
        camera: usize,
        rig_index: usize,
        sensor: SensorModel,
        scene_seed: u64,
    ) -> Self {
        let mut c = Self::new(
            scene,
            camera,
            sensor,
            scene_seed.wrapping_add(1000 + rig_index as u64),
        );
        c.noise_stream = rig_index as u64;
        c
    }

    pub fn width(&self) -> u32 {
        self.scene.cameras[self.camera].width
    }
    pub fn height(&self) -> u32 {
        self.scene.cameras[self.camera].height
    }

    /// Scene radiance at this camera for a projector raster (1 = lit), including
    /// the projector's dark level.
    pub fn render(&self, raster: &[u8]) -> Vec<Rgb> {
        self.render_light(&self.scene.light(raster))
    }

    /// Scene radiance at this camera for the light the projector emits
    /// ([`SimScene::light`]), which all cameras of a frame share.
    pub fn render_light(&self, light: &Light) -> Vec<Rgb> {
        self.scene.cameras[self.camera].render(self.scene.projector(), light)
    }

    /// Exposes an already rendered radiance image once per bracket entry. The
    /// noise is a function of the camera, `frame_id` (the frame's number in the
    /// capture) and the exposure's place in the bracket, so a frame retaken or
    /// processed out of order sees the noise it would have seen in order.
    pub fn expose_bracket(
        &self,
        radiance: &[Rgb],
        exposures_us: &[u32],
        gain: f32,
        frame_id: u64,
    ) -> Vec<RawFrame> {
        exposures_us
            .iter()
            .enumerate()
            .map(|(k, &t)| {
                let rng = Rng::derive(self.seed, self.noise_stream, (frame_id << 8) | k as u64);
                self.sensor.expose(radiance, t, gain, rng)
            })
            .collect()
    }
}

/// A view's rectangle of its sensor frame: x, y, width, height.
pub type Rect = (u32, u32, u32, u32);

/// One sensor frame of a mirror array (or any camera cut into views): every
/// view renders its viewpoint of the light `light` into its rectangle
/// `(x, y, width, height)` of a frame of `width` x `height` pixels; the rest of
/// the frame is dark.
pub fn compose_views(
    views: &[(&SimCamera, Rect)],
    width: u32,
    height: u32,
    light: &Light,
) -> Vec<Rgb> {
    let mut full = vec![[0.0f32; 3]; (width * height) as usize];
    let renders: Vec<Vec<Rgb>> = views
        .par_iter()
        .map(|(s, _)| s.render_light(light))
        .collect();
    for ((_, (x, y, w, _)), r) in views.iter().zip(&renders) {
        for (row, src) in r.chunks(*w as usize).enumerate() {
            let at = ((y + row as u32) * width + x) as usize;
            full[at..at + *w as usize].copy_from_slice(src);
        }
    }
    full
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sensor_is_linear_in_exposure_and_saturates() {
        let s = SensorModel {
            shot_noise: false,
            read_noise_dn: 0.0,
            ..Default::default()
        };
        let r = [[0.5f32, 1.0, 2.0]];
        let a = s.expose(&r, 100, 1.0, Rng::new(1));
        let b = s.expose(&r, 200, 1.0, Rng::new(1));
        let scale = s.response().radiometric_scale;
        for c in 0..3 {
            let va = (a.data[0][c] as f32 - s.black_level_dn) / (100.0 * scale);
            let vb = (b.data[0][c] as f32 - s.black_level_dn) / (200.0 * scale);
            assert!((va - r[0][c]).abs() / r[0][c] < 0.02, "{va} vs {}", r[0][c]);
            assert!((vb - r[0][c]).abs() / r[0][c] < 0.01);
        }
        let sat = s.expose(&r, 1_000_000, 1.0, Rng::new(1));
        assert_eq!(sat.data[0], [4095; 3]);
    }

    /// The DN of a uniform patch has the model's mean and variance: shot noise
    /// `conv^2 e`, read noise, and a twelfth of a DN of quantisation.
    #[test]
    fn noise_has_the_variance_of_shot_and_read_noise() {
        let s = SensorModel::default();
        let conv = s.conversion() as f64;
        let n = 200_000;
        for r in [0.125f32, 1.25, 10.0] {
            let e = r as f64 * 100.0 * s.sensitivity as f64;
            let frame = s.expose(&vec![[r; 3]; n], 100, 1.0, Rng::new(r.to_bits() as u64));
            let var_model = conv * conv * e + (s.read_noise_dn as f64).powi(2) + 1.0 / 12.0;
            for ch in 0..3 {
                let v: Vec<f64> = frame.data.iter().map(|d| d[ch] as f64).collect();
                let mean = v.iter().sum::<f64>() / n as f64;
                let var = v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n as f64;
                let mean_model = s.black_level_dn as f64 + conv * e;
                // Five standard errors of each.
                let (se_mean, se_var) = (
                    (var_model / n as f64).sqrt(),
                    var_model * (2.0 / n as f64).sqrt(),
                );
                assert!(
                    (mean - mean_model).abs() < 5.0 * se_mean,
                    "{e} electrons, channel {ch}: mean {mean}, model {mean_model}"
                );
                assert!(
                    (var - var_model).abs() < 5.0 * se_var,
                    "{e} electrons, channel {ch}: variance {var}, model {var_model}"
                );
            }
        }
    }
}
