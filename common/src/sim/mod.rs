//! The simulated world: scenes with exact ground-truth transport, the sensor
//! model of a simulated camera, and a seeded random number generator. Lets every
//! part of the rig run and be measured without hardware. Depends on nothing but
//! the rest of `common`; nothing outside tests and simulated drivers depends on it.

mod file;
pub mod render;
pub mod rng;
pub mod scene;
pub mod sensor;

pub use render::Light;
pub use rng::Rng;
pub use scene::{CameraPose, CameraTruth, Region, SceneKind, SceneParams, SimCameraSpec, SimScene};
pub use sensor::{compose_views, Rect, SensorModel, SimCamera};
