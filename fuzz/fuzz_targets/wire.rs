//! The coordinator-agent protocol (`common::wire`): every message a peer can
//! send, decoded from arbitrary bytes with the limits the binaries read it
//! with. Decoding never panics; a message that decodes re-encodes to a message
//! that decodes to the same value (and the same bytes). The patterns a
//! decoded message carries are checked against a projector and, where the
//! check passes, rasterised, as the agents and the projector window do.
#![no_main]

use common::geometry::ProjectorSize;
use common::pattern::Pattern;
use common::wire::{
    self, AgentMessage, ColumnHeader, CoordinatorMessage, MAX_COLUMN_HEADER, MAX_CONTROL_MESSAGE,
};
use libfuzzer_sys::fuzz_target;
use serde::{de::DeserializeOwned, Serialize};
use std::fmt::Debug;

fn round_trip<T: Serialize + DeserializeOwned + Debug>(what: &'static str, msg: &T) {
    let bytes = wire::encode(msg);
    let back: T = wire::decode_framed(what, &bytes, u32::MAX)
        .unwrap_or_else(|e| panic!("{what} re-encoded from {msg:?} does not decode: {e}"));
    // Debug, not PartialEq: a NaN gain is the same message.
    assert_eq!(format!("{back:?}"), format!("{msg:?}"), "{what} round trip");
    assert_eq!(wire::encode(&back), bytes, "{what} re-encoding");
}

/// Decodes `data` as a framed message and as a bare body.
fn each<T: Serialize + DeserializeOwned + Debug>(
    what: &'static str,
    data: &[u8],
    limit: u32,
) -> Vec<T> {
    let mut out = Vec::new();
    if let Ok(m) = wire::decode_framed::<T>(what, data, limit) {
        round_trip(what, &m);
        out.push(m);
    }
    if data.len() <= limit as usize {
        if let Ok(m) = wire::decode::<T>(what, data) {
            round_trip(what, &m);
            out.push(m);
        }
    }
    out
}

/// A pattern from the network is checked before it is rasterised.
fn show(pattern: &Pattern) {
    for p in [ProjectorSize::new(37, 21), ProjectorSize::new(1, 1)] {
        if pattern.check(p).is_ok() {
            let mut raster = vec![0u8; p.pixels()];
            pattern.rasterize(p, &mut raster);
        }
    }
}

fuzz_target!(|data: &[u8]| {
    for m in each::<CoordinatorMessage>("control message", data, MAX_CONTROL_MESSAGE) {
        match &m {
            CoordinatorMessage::Level(plan) => plan.frames.iter().for_each(show),
            CoordinatorMessage::Frame(f) => {
                f.pattern.iter().for_each(show);
                let _ = f.pattern_in(None);
            }
            _ => {}
        }
    }
    each::<AgentMessage>("control message", data, MAX_CONTROL_MESSAGE);
    each::<ColumnHeader>("column header", data, MAX_COLUMN_HEADER);
});
