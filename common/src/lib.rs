//! `common`: everything the coordinator and the node agents share, and
//! everything that does no I/O of its own.
//!
//! Map of the modules, in the order data flows through a capture:
//!
//! - [`geometry`]: projector blocks: the quad-tree (any projector size) and square grids.
//! - [`pattern`]: what the projector shows, described compactly, and its raster.
//! - [`hamming`]: error-correcting block labels of the fixed block scan.
//! - [`colouring`]: the conflict graph of a level and its colouring into frames.
//! - [`acquisition`]: the four schemes as sans-IO planners and pixel trackers.
//! - [`hdr`]: brackets, the dark reference, the HDR merge.
//! - [`pipeline`]: one camera's frames from calibration to T entries (agent side).
//! - [`transport`]: the measured T, per camera and level, CSC over blocks.
//! - [`column`]: the wire encoding of T entries (sparse columns, zstd) from agents.
//! - [`relight`]: dual images and primal relighting from the hierarchical T.
//! - [`sim`]: simulated scenes with exact ground truth, the sensor model.
//! - [`capture`]: a whole capture in one process, and its evaluation.
//! - [`config`]: the rig config.
//! - [`io`]: images (PNG, EXR, npy) and transport files.
//! - [`wire`]: the coordinator-agent protocol: messages, framing, limits.
//! - [`net`]: the rig CA, QUIC endpoints with mutual TLS, framed streams.
//! - [`store`]: the reflectance field store on disk.
//! - [`npz`]: export of one camera's full-resolution T for scipy.
//! - [`logging`]: tracing set-up of both binaries.
//! - [`lightfield`]: 4D light fields (one pattern per virtual projector) for relighting.
//! - [`benchdata`]: the kernel benchmarks' inputs (`coordinator bench`, `cargo bench`).

// Pixel loops index several parallel arrays by the same index on purpose.
#![allow(clippy::needless_range_loop)]

pub mod acquisition;
pub mod benchdata;
pub mod brackets;
pub mod capture;
pub mod colouring;
pub mod column;
pub mod config;
pub mod geometry;
pub mod hamming;
pub mod hdr;
pub mod io;
pub mod lightfield;
pub mod logging;
pub mod net;
pub mod npz;
pub mod pattern;
pub mod pipeline;
pub mod relight;
pub mod sim;
pub mod store;
pub mod transport;
pub mod wire;

/// The software version, recorded in reports and stores.
pub const VERSION: &str = env!("CARGO_PKG_VERSION");
