//! The rig config (TOML): projector, cameras, scene (for the simulated rig),
//! capture scheme and bracket. Parsed and checked before anything starts; every
//! error names the file, the key and the problem. Example: `configs/demo.toml`.

use crate::capture::CaptureSettings;
use crate::geometry::ProjectorSize;
use crate::sim::{CameraPose, SceneKind, SceneParams, SensorModel, SimCameraSpec};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// The embedded default rig: the simulated demo.
pub const DEMO_CONFIG: &str = include_str!("../../configs/demo.toml");

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RigConfig {
    pub projector: ProjectorConfig,
    #[serde(default)]
    pub scene: SceneConfig,
    pub capture: CaptureSettings,
    /// Sensor model of the simulated cameras.
    #[serde(default)]
    pub sensor: SensorModel,
    pub cameras: Vec<CameraConfig>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ProjectorConfig {
    pub width: u32,
    pub height: u32,
    /// Light a black pattern still emits, as a fraction of white (simulated projector).
    #[serde(default = "default_dark_level")]
    pub dark_level: f32,
    /// Point spread of a projector pixel, Gaussian sigma in projector pixels (simulated).
    #[serde(default = "default_psf")]
    pub psf_sigma_px: f32,
}

fn default_dark_level() -> f32 {
    0.002
}
fn default_psf() -> f32 {
    0.8
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SceneConfig {
    pub kind: SceneKind,
    #[serde(default = "default_seed")]
    pub seed: u64,
    /// For `kind = "file"`: one dense `.npy` transport file per camera, relative to the config file.
    #[serde(default)]
    pub transport_files: Vec<PathBuf>,
}

fn default_seed() -> u64 {
    1
}

impl Default for SceneConfig {
    fn default() -> Self {
        SceneConfig {
            kind: SceneKind::MirrorCaustic,
            seed: 1,
            transport_files: Vec::new(),
        }
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraConfig {
    pub name: String,
    pub width: u32,
    pub height: u32,
    /// Where the camera stands (simulated rig); a ring around the scene by default.
    #[serde(default)]
    pub pose: Option<CameraPose>,
}

/// A config error: the file, the key and what is wrong.
#[derive(Debug, thiserror::Error)]
#[error("{file}: {key}: {problem}")]
pub struct ConfigError {
    pub file: String,
    pub key: String,
    pub problem: String,
}

impl RigConfig {
    /// Parses and checks a config; `file` names it in errors and anchors relative paths.
    pub fn parse(text: &str, file: &Path) -> Result<RigConfig, ConfigError> {
        let name = file.display().to_string();
        let mut cfg: RigConfig = toml::from_str(text).map_err(|e| {
            let span = e.span().map(|s| {
                let line = text[..s.start.min(text.len())].matches('\n').count() + 1;
                format!("line {line}")
            });
            ConfigError {
                file: name.clone(),
                key: span.unwrap_or_else(|| "(document)".into()),
                problem: e.message().to_string(),
            }
        })?;
        let base = file.parent().unwrap_or(Path::new("."));
        for f in cfg.scene.transport_files.iter_mut() {
            if f.is_relative() {
                *f = base.join(&*f);
            }
        }
        cfg.validate().map_err(|(key, problem)| ConfigError {
            file: name,
            key,
            problem,
        })?;
        Ok(cfg)
    }

    pub fn load(path: &Path) -> Result<RigConfig, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|e| ConfigError {
            file: path.display().to_string(),
            key: "(file)".into(),
            problem: e.to_string(),
        })?;
        Self::parse(&text, path)
    }

    pub fn demo() -> RigConfig {
        Self::parse(DEMO_CONFIG, Path::new("configs/demo.toml"))
            .expect("the embedded demo config is valid")
    }

    fn validate(&self) -> Result<(), (String, String)> {
        let e = |k: &str, p: String| Err((k.to_string(), p));
        let p = &self.projector;
        if p.width == 0 || p.height == 0 || p.width > 16384 || p.height > 16384 {
            return e(
                "projector",
                format!(
                    "size {}x{} must be 1..=16384 on each side",
                    p.width, p.height
                ),
            );
        }
        if !(0.0..0.5).contains(&p.dark_level) {
            return e(
                "projector.dark_level",
                format!("{} must be in [0, 0.5)", p.dark_level),
            );
        }
        if !(p.psf_sigma_px > 0.05 && p.psf_sigma_px <= 8.0) {
            return e(
                "projector.psf_sigma_px",
                format!("{} must be in (0.05, 8]", p.psf_sigma_px),
            );
        }
        if self.cameras.is_empty() {
            return e("cameras", "at least one camera is needed".into());
        }
        for (i, c) in self.cameras.iter().enumerate() {
            if c.width == 0 || c.height == 0 || c.width > 16384 || c.height > 16384 {
                return e(
                    &format!("cameras[{i}]"),
                    format!(
                        "size {}x{} must be 1..=16384 on each side",
                        c.width, c.height
                    ),
                );
            }
            if self.cameras[..i].iter().any(|o| o.name == c.name) {
                return e(
                    &format!("cameras[{i}].name"),
                    format!("'{}' is used twice", c.name),
                );
            }
        }
        if let Err(m) = self.capture.scheme.validate(self.projector_size()) {
            return e("capture.scheme", m);
        }
        if let Err(m) = self.capture.validate() {
            return e("capture", m);
        }
        if let Err(m) = self.sensor.validate() {
            return e("sensor", m);
        }
        if self.scene.kind == SceneKind::File
            && self.scene.transport_files.len() != self.cameras.len()
        {
            return e(
                "scene.transport_files",
                format!(
                    "{} files for {} cameras: one per camera",
                    self.scene.transport_files.len(),
                    self.cameras.len()
                ),
            );
        }
        Ok(())
    }

    pub fn projector_size(&self) -> ProjectorSize {
        ProjectorSize::new(self.projector.width, self.projector.height)
    }

    /// The simulated scene this config describes.
    pub fn scene_params(&self) -> SceneParams {
        let n = self.cameras.len();
        SceneParams {
            kind: self.scene.kind.clone(),
            seed: self.scene.seed,
            projector: self.projector_size(),
            cameras: self
                .cameras
                .iter()
                .enumerate()
                .map(|(i, c)| SimCameraSpec {
                    width: c.width,
                    height: c.height,
                    pose: c.pose.clone().unwrap_or_else(|| CameraPose::ring(n, i)),
                })
                .collect(),
            psf_sigma_px: self.projector.psf_sigma_px,
            projector_dark_level: self.projector.dark_level,
            transport_files: self.scene.transport_files.clone(),
        }
    }

    /// Replaces the cameras with `n` cameras of one size, named `cam0..`.
    pub fn set_cameras(&mut self, n: usize, width: u32, height: u32) {
        self.cameras = (0..n)
            .map(|i| CameraConfig {
                name: format!("cam{i}"),
                width,
                height,
                pose: None,
            })
            .collect();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_demo_config_parses() {
        let c = RigConfig::demo();
        assert!(c.cameras.len() >= 2);
    }

    #[test]
    fn errors_name_file_key_and_problem() {
        let bad = DEMO_CONFIG.replacen("width = 256", "width = 0", 1);
        let err = RigConfig::parse(&bad, Path::new("rig.toml"))
            .unwrap_err()
            .to_string();
        assert!(err.starts_with("rig.toml: projector: "), "{err}");
        let bad = DEMO_CONFIG.replace("[projector]", "[projector]\nbrightness = 3");
        let err = RigConfig::parse(&bad, Path::new("rig.toml"))
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("rig.toml") && err.contains("brightness"),
            "{err}"
        );
        let bad = DEMO_CONFIG.replace("exposures_us = [", "exposures_us = [0, ");
        let err = RigConfig::parse(&bad, Path::new("rig.toml"))
            .unwrap_err()
            .to_string();
        assert!(err.contains("capture") && err.contains("0 us"), "{err}");
    }
}
