//! The node agent of the dual photography rig: one per camera host. It joins
//! the coordinator over QUIC (mutual TLS), exposes its cameras inside each
//! projector frame's display window, merges HDR brackets, tracks every camera
//! pixel's candidate blocks and returns compressed T columns.
//!
//! With the `aravis` feature: GenICam cameras through libaravis ([`gige`]),
//! and the simulated GigE Vision camera host ([`fake_gige`]).

pub mod agent;
pub mod camera;
#[cfg(feature = "aravis")]
pub mod fake_gige;
#[cfg(feature = "aravis")]
pub mod gige;
pub mod pixels;
pub mod process;
