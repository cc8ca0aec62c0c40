//! 4D light fields for relighting the dual image: one 2D pattern per virtual
//! projector (each camera of the capture is a projector in the dual), described
//! in a TOML file (`docs/light-fields.md`, examples in `configs/light-*.toml`).
//!
//! A light field is a sum of lights: a floodlight over some virtual projectors,
//! a point light (one virtual projector), an area light (virtual projectors
//! weighted by how close their poses are to a direction, or by explicit
//! weights), a beam (a disc in one virtual projector's image, optionally swept
//! across it in steps), or a matte image per virtual projector. Building one
//! reads image files only; it never touches the store.

use crate::acquisition::Rgb;
use crate::io::{read_npy_f32, read_png};
use crate::sim::CameraPose;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// A virtual projector: a camera of the capture.
#[derive(Clone, Debug, PartialEq)]
pub struct VirtualProjector {
    pub width: u32,
    pub height: u32,
    pub pose: Option<CameraPose>,
}

/// One light of a light field.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum Light {
    /// Every pixel of the listed virtual projectors (all if empty).
    Flood {
        #[serde(default)]
        cameras: Vec<usize>,
        #[serde(default = "white")]
        colour: Rgb,
    },
    /// One virtual projector fully lit: a point light at that camera's centre of
    /// projection (Figure 11c).
    Point {
        camera: usize,
        #[serde(default = "white")]
        colour: Rgb,
    },
    /// Virtual projectors weighted into an area light (Figure 15b): by `weights`
    /// (one per listed camera), or by a Gaussian of each camera's angular
    /// distance to the direction `azimuth_deg`, `elevation_deg` with
    /// `spread_deg` sigma (needs camera poses in the store).
    Area {
        #[serde(default)]
        cameras: Vec<usize>,
        #[serde(default)]
        weights: Vec<f32>,
        azimuth_deg: Option<f32>,
        elevation_deg: Option<f32>,
        #[serde(default = "default_spread")]
        spread_deg: f32,
        #[serde(default = "white")]
        colour: Rgb,
    },
    /// A disc of light in one virtual projector's image: a beam into the scene
    /// (Figure 10). With `sweep_to` and `steps`, the beam moves in `steps`
    /// equal steps from `centre` to `sweep_to`, one output image per step.
    Beam {
        camera: usize,
        centre: [f32; 2],
        radius_px: f32,
        sweep_to: Option<[f32; 2]>,
        #[serde(default = "one")]
        steps: u32,
        #[serde(default = "white")]
        colour: Rgb,
    },
    /// A matte: an image (PNG, sRGB-decoded, or float32 `.npy` H x W x 3) of the
    /// camera's size, relative to the light field file (Figures 1d, 11d).
    Image {
        camera: usize,
        file: PathBuf,
        #[serde(default = "white")]
        colour: Rgb,
    },
}

fn white() -> Rgb {
    [1.0; 3]
}
fn default_spread() -> f32 {
    20.0
}
fn one() -> u32 {
    1
}

/// A light field file.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LightField {
    #[serde(rename = "light")]
    pub lights: Vec<Light>,
}

impl LightField {
    /// Parses a light field; relative image paths are taken from `file`'s directory.
    pub fn parse(text: &str, file: &Path) -> Result<LightField, String> {
        let mut lf: LightField =
            toml::from_str(text).map_err(|e| format!("{}: {}", file.display(), e.message()))?;
        let base = file.parent().unwrap_or(Path::new("."));
        for l in &mut lf.lights {
            if let Light::Image { file: f, .. } = l {
                if f.is_relative() {
                    *f = base.join(&*f);
                }
            }
        }
        if lf.lights.is_empty() {
            return Err(format!("{}: no [[light]]", file.display()));
        }
        Ok(lf)
    }

    pub fn load(path: &Path) -> Result<LightField, String> {
        let text = std::fs::read_to_string(path).map_err(|e| format!("{}: {e}", path.display()))?;
        Self::parse(&text, path)
    }

    /// How many images the light field makes (swept beams make several).
    pub fn steps(&self) -> u32 {
        self.lights
            .iter()
            .map(|l| match l {
                Light::Beam { steps, .. } => (*steps).max(1),
                _ => 1,
            })
            .max()
            .unwrap_or(1)
    }

    /// The pattern of every virtual projector at sweep step `step`
    /// (`None`: that projector stays dark).
    pub fn patterns(
        &self,
        cams: &[VirtualProjector],
        step: u32,
    ) -> Result<Vec<Option<Vec<Rgb>>>, String> {
        let mut out: Vec<Option<Vec<Rgb>>> = vec![None; cams.len()];
        let check = |c: usize, what: &str| {
            if c < cams.len() {
                Ok(())
            } else {
                Err(format!(
                    "{what} names camera {c}; the capture has {} (0..{})",
                    cams.len(),
                    cams.len()
                ))
            }
        };
        let mut add = |c: usize, f: &dyn Fn(u32, u32) -> Rgb| {
            let v = &cams[c];
            let pat = out[c].get_or_insert_with(|| vec![[0.0; 3]; (v.width * v.height) as usize]);
            for y in 0..v.height {
                for x in 0..v.width {
                    let a = f(x, y);
                    let p = &mut pat[(y * v.width + x) as usize];
                    for k in 0..3 {
                        p[k] += a[k];
                    }
                }
            }
        };
        for l in &self.lights {
            match l {
                Light::Flood { cameras, colour } => {
                    let list: Vec<usize> = if cameras.is_empty() {
                        (0..cams.len()).collect()
                    } else {
                        cameras.clone()
                    };
                    for &c in &list {
                        check(c, "a flood light")?;
                        add(c, &|_, _| *colour);
                    }
                }
                Light::Point { camera, colour } => {
                    check(*camera, "a point light")?;
                    add(*camera, &|_, _| *colour);
                }
                Light::Area {
                    cameras,
                    weights,
                    azimuth_deg,
                    elevation_deg,
                    spread_deg,
                    colour,
                } => {
                    let list: Vec<usize> = if cameras.is_empty() {
                        (0..cams.len()).collect()
                    } else {
                        cameras.clone()
                    };
                    let w: Vec<f32> = if !weights.is_empty() {
                        if weights.len() != list.len() {
                            return Err(format!(
                                "an area light has {} weights for {} cameras",
                                weights.len(),
                                list.len()
                            ));
                        }
                        weights.clone()
                    } else {
                        let (Some(az), Some(el)) = (azimuth_deg, elevation_deg) else {
                            return Err(
                                "an area light needs weights, or azimuth_deg and elevation_deg"
                                    .into(),
                            );
                        };
                        let mut w = Vec::new();
                        for &c in &list {
                            check(c, "an area light")?;
                            let pose = cams[c].pose.as_ref().ok_or_else(|| {
                                format!("an area light by direction needs camera {c}'s pose, which the store does not hold")
                            })?;
                            let a = angle_deg(*az, *el, pose.azimuth_deg, pose.elevation_deg);
                            w.push((-0.5 * (a / spread_deg.max(1e-3)).powi(2)).exp());
                        }
                        w
                    };
                    for (&c, &wc) in list.iter().zip(&w) {
                        check(c, "an area light")?;
                        if wc != 0.0 {
                            add(c, &|_, _| colour.map(|v| v * wc));
                        }
                    }
                }
                Light::Beam {
                    camera,
                    centre,
                    radius_px,
                    sweep_to,
                    steps,
                    colour,
                } => {
                    check(*camera, "a beam")?;
                    let t = if *steps > 1 {
                        step.min(steps - 1) as f32 / (steps - 1) as f32
                    } else {
                        0.0
                    };
                    let end = sweep_to.unwrap_or(*centre);
                    let cx = centre[0] + t * (end[0] - centre[0]);
                    let cy = centre[1] + t * (end[1] - centre[1]);
                    let r2 = radius_px * radius_px;
                    add(*camera, &|x, y| {
                        let (dx, dy) = (x as f32 + 0.5 - cx, y as f32 + 0.5 - cy);
                        if dx * dx + dy * dy <= r2 {
                            *colour
                        } else {
                            [0.0; 3]
                        }
                    });
                }
                Light::Image {
                    camera,
                    file,
                    colour,
                } => {
                    check(*camera, "an image light")?;
                    let v = &cams[*camera];
                    let img = read_matte(file, v.width, v.height)?;
                    add(*camera, &|x, y| {
                        let p = img[(y * v.width + x) as usize];
                        [p[0] * colour[0], p[1] * colour[1], p[2] * colour[2]]
                    });
                }
            }
        }
        Ok(out)
    }
}

/// Angle between two directions given as azimuth and elevation, degrees.
fn angle_deg(az0: f32, el0: f32, az1: f32, el1: f32) -> f32 {
    let v = |az: f32, el: f32| {
        let (a, e) = (az.to_radians(), el.to_radians());
        [e.cos() * a.sin(), e.sin(), e.cos() * a.cos()]
    };
    let (a, b) = (v(az0, el0), v(az1, el1));
    let d = (a[0] * b[0] + a[1] * b[1] + a[2] * b[2]).clamp(-1.0, 1.0);
    d.acos().to_degrees()
}

/// Reads an image of exactly `width x height`: PNG (sRGB decoded) or `.npy`.
pub fn read_matte(path: &Path, width: u32, height: u32) -> Result<Vec<Rgb>, String> {
    let is_npy = path.extension().is_some_and(|e| e == "npy");
    let (w, h, data) = if is_npy {
        let (shape, v) = read_npy_f32(path).map_err(|e| e.to_string())?;
        let (h, w) = match shape[..] {
            [h, w, 3] => (h, w),
            [h, w] => (h, w),
            _ => {
                return Err(format!(
                    "{}: shape {shape:?}, want (height, width, 3) or (height, width)",
                    path.display()
                ))
            }
        };
        let data: Vec<Rgb> = if shape.len() == 3 {
            v.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect()
        } else {
            v.iter().map(|&x| [x; 3]).collect()
        };
        (w as u32, h as u32, data)
    } else {
        let img = read_png(path, true).map_err(|e| e.to_string())?;
        (img.width, img.height, img.data)
    };
    if (w, h) != (width, height) {
        return Err(format!(
            "{}: {w}x{h}, the virtual projector (camera) is {width}x{height}",
            path.display()
        ));
    }
    Ok(data)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cams() -> Vec<VirtualProjector> {
        (0..3)
            .map(|i| VirtualProjector {
                width: 4,
                height: 3,
                pose: Some(CameraPose::ring(3, i)),
            })
            .collect()
    }

    #[test]
    fn lights_build_the_patterns_they_describe() {
        let lf = LightField::parse(
            r#"
            [[light]]
            kind = "point"
            camera = 1
            colour = [1.0, 0.5, 0.25]
            [[light]]
            kind = "beam"
            camera = 2
            centre = [0.5, 0.5]
            radius_px = 0.6
            sweep_to = [3.5, 0.5]
            steps = 4
            "#,
            Path::new("lf.toml"),
        )
        .unwrap();
        assert_eq!(lf.steps(), 4);
        let p = lf.patterns(&cams(), 0).unwrap();
        assert!(p[0].is_none());
        assert!(p[1]
            .as_ref()
            .unwrap()
            .iter()
            .all(|&v| v == [1.0, 0.5, 0.25]));
        let beam = p[2].as_ref().unwrap();
        assert_eq!(beam[0], [1.0; 3]);
        assert_eq!(beam.iter().filter(|v| v[0] > 0.0).count(), 1);
        // The last step lights the other end of the row.
        let p = lf.patterns(&cams(), 3).unwrap();
        let beam = p[2].as_ref().unwrap();
        assert_eq!(beam[3], [1.0; 3]);
        assert_eq!(beam[0], [0.0; 3]);
    }

    #[test]
    fn an_area_light_weights_cameras_by_direction() {
        let c = cams();
        let pose = c[0].pose.clone().unwrap();
        let text = format!(
            "[[light]]\nkind = \"area\"\nazimuth_deg = {}\nelevation_deg = {}\nspread_deg = 5.0\n",
            pose.azimuth_deg, pose.elevation_deg
        );
        let lf = LightField::parse(&text, Path::new("lf.toml")).unwrap();
        let p = lf.patterns(&c, 0).unwrap();
        let w0 = p[0].as_ref().unwrap()[0][0];
        assert!((w0 - 1.0).abs() < 1e-5, "{w0}");
        let w1 = p[1].as_ref().map_or(0.0, |v| v[0][0]);
        assert!(w1 < 0.01, "{w1}");
        let bad = LightField::parse(
            "[[light]]\nkind = \"point\"\ncamera = 7\n",
            Path::new("x.toml"),
        )
        .unwrap()
        .patterns(&c, 0)
        .unwrap_err();
        assert!(bad.contains("camera 7"), "{bad}");
    }
}
