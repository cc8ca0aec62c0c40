//! The wire protocol between the coordinator and the node agents: message types,
//! their framing and their limits. Documented for implementers in
//! `docs/protocol.md`; this module and that page must agree.
//!
//! Every message is a little-endian `u32` byte length followed by that many bytes
//! of postcard 1.x (its wire format is specified and stable for all of 1.x).
//! Enums are append-only: new variants go at the end, and a peer that sends a
//! variant the other does not know gets its connection closed with
//! "malformed message". [`PROTOCOL_VERSION`] is checked at join.
//!
//! Sans-IO: encoding and decoding of byte buffers only. Decoding input from the
//! network never panics and never allocates more than the message's limit.

use crate::acquisition::{LevelPlan, LevelSummary};
use crate::column::ValueFormat;
use crate::geometry::BlockGrid;
use crate::pattern::Pattern;
use serde::{de::DeserializeOwned, Deserialize, Serialize};

/// Bumped on every incompatible change; checked at join.
pub const PROTOCOL_VERSION: u32 = 8;

/// Largest control-stream message (a level plan of a 4K projector at pixel level
/// fits with room to spare).
pub const MAX_CONTROL_MESSAGE: u32 = 64 << 20;
/// Largest column-stream header.
pub const MAX_COLUMN_HEADER: u32 = 4 << 10;
/// Largest encoded column blob (one part of one camera's level).
pub const MAX_COLUMN_BLOB: u32 = 64 << 20;
/// Entries an agent puts in one column blob at most.
pub const MAX_ENTRIES_PER_BLOB: usize = 4 << 20;

/// QUIC application close codes; the close reason says why in words.
/// An agent retries after `CLOSE_DONE` and `CLOSE_BUSY` and gives up after
/// `CLOSE_REFUSED`; the others mean a connection went wrong, and it reconnects.
pub mod close {
    /// A capture ended normally (or the coordinator is shutting down).
    pub const DONE: u32 = 0;
    /// The join was refused (or, from an agent, its session failed).
    pub const REFUSED: u32 = 1;
    /// The control stream broke or carried a bad message.
    pub const CONTROL: u32 = 2;
    /// A column stream was refused.
    pub const COLUMNS: u32 = 3;
    /// A capture is running that this peer is not part of: try later.
    pub const BUSY: u32 = 4;
    /// A newer connection of the same agent replaced this one.
    pub const SUPERSEDED: u32 = 5;
}

/// The level id of the calibration (floodlit) frame's entries and summary.
pub const CALIBRATION_LEVEL: u32 = u32::MAX;

/// A camera (or sub-view) an agent declares at join.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct CameraInfo {
    /// The camera's name in the rig config.
    pub name: String,
    pub width: u32,
    pub height: u32,
    /// Driver, for logs ("sim", "aravis").
    pub driver: String,
}

/// First message on the control stream, agent to coordinator.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Join {
    pub protocol_version: u32,
    /// Must match the agent's certificate (its DNS subject name) and a name in
    /// the rig config's `[[agents]]`.
    pub agent: String,
    pub software: String,
    pub cameras: Vec<CameraInfo>,
}

/// The capture an agent joined.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Welcome {
    pub protocol_version: u32,
    pub session_id: u64,
    /// The rig config (TOML, paths absolute), from which the agent takes the
    /// capture settings and, for simulated cameras, the simulated world.
    pub rig_config: String,
    /// Rig camera index of each camera the agent declared, in join order: T
    /// columns are sent under these indices.
    pub camera_indices: Vec<u32>,
    /// How the agent encodes T values.
    pub values: ValueFormat,
}

/// What a frame is for.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum FrameKind {
    /// The floodlit calibration frame (possibly one more, shorter, exposure of it).
    Flood,
    /// A dark calibration bracket.
    Dark,
    /// Frame `index` of level `level` (whose plan the agent received).
    Level { level: u32, index: u32 },
}

/// The schedule and timing of one projector frame, coordinator to agents.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FrameSchedule {
    /// Unique within the session, increasing.
    pub frame_id: u64,
    /// 0 for the first showing; retakes of a missed frame count up.
    pub attempt: u32,
    pub kind: FrameKind,
    /// What the projector shows. For level frames the pattern is in the level's
    /// plan (block ids of the level's grid) and is not repeated here.
    pub pattern: Option<Pattern>,
    /// The bracket each camera exposes, shortest first.
    pub exposures_us: Vec<u32>,
    pub gain: f32,
    /// When the pattern is on screen (settled), coordinator clock, ns since the Unix epoch.
    pub display_start_ns: u64,
    /// How long it stays: every exposure of the bracket must fall inside
    /// `[display_start_ns, display_start_ns + window_ns]`.
    pub window_ns: u64,
}

impl FrameSchedule {
    /// The pattern this frame shows: its own, or frame `index` of its level's
    /// plan (`plan`, the last `Level` message received).
    pub fn pattern_in<'a>(&'a self, plan: Option<&'a LevelPlan>) -> Result<&'a Pattern, String> {
        match self.kind {
            FrameKind::Flood | FrameKind::Dark => self
                .pattern
                .as_ref()
                .ok_or_else(|| "a calibration frame without its pattern".to_string()),
            FrameKind::Level { level, index } => {
                let plan = plan
                    .filter(|p| p.index == level)
                    .ok_or_else(|| format!("frame of level {level}, whose plan did not come"))?;
                plan.frames.get(index as usize).ok_or_else(|| {
                    format!(
                        "frame {index} of level {level}, which has {} frames",
                        plan.frames.len()
                    )
                })
            }
        }
    }
}

/// Coordinator to agent, on the control stream.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub enum CoordinatorMessage {
    Welcome(Welcome),
    /// Join refused; the connection closes after it.
    Reject {
        reason: String,
    },
    ClockPong {
        seq: u64,
        agent_sent_ns: u64,
        coordinator_ns: u64,
    },
    /// The pattern schedule of a level: which blocks every frame lights.
    Level(LevelPlan),
    Frame(FrameSchedule),
    /// All frames of `level` (or [`CALIBRATION_LEVEL`]) were shown: finish it and
    /// send its summaries and columns.
    EndLevel {
        level: u32,
    },
    /// Camera `camera`'s columns of `level` are durable in the store.
    Ack {
        level: u32,
        camera: u32,
    },
    /// The capture is complete.
    Finish,
    /// The capture stopped; the connection closes after it.
    Abort {
        reason: String,
    },
    /// Resuming a capture: camera `camera`'s pipeline state after `level`
    /// ([`CALIBRATION_LEVEL`] for the calibration), as the agent sent it, and
    /// the calibration's (which alone carries the dark reference; empty when
    /// `level` is the calibration).
    Restore {
        camera: u32,
        level: u32,
        #[serde(with = "bytes")]
        state: Vec<u8>,
        #[serde(with = "bytes")]
        calibration: Vec<u8>,
    },
}

/// When one camera exposed a frame's bracket, coordinator clock.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CameraExposure {
    pub camera: u32,
    pub start_ns: u64,
    pub end_ns: u64,
    /// The camera's own timestamp of each frame of the bracket (its clock;
    /// empty for simulated cameras).
    pub device_timestamps_ns: Vec<u64>,
    /// For floodlit frames: the shortest exposure saturates somewhere. For
    /// level frames: the camera saturated at the frame's shortest exposure
    /// while a shorter one is calibrated, and did not use the frame; the
    /// coordinator shows it again with every calibrated exposure.
    pub saturated: bool,
}

/// A frame is exposed and processed (or was missed and must be retaken).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FrameDone {
    pub frame_id: u64,
    pub attempt: u32,
    /// An exposure fell outside the display window: nothing of this attempt was used.
    pub missed: bool,
    pub cameras: Vec<CameraExposure>,
}

/// Calibration figures of one camera.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CameraCalibration {
    pub dark_noise_dn: f32,
    pub noise_floor: f32,
}

/// One camera's result of a level.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CameraLevel {
    pub camera: u32,
    pub summary: LevelSummary,
    /// Column blobs sent for this camera and level, and the entries in them.
    pub parts: u32,
    pub entries: u64,
    /// Set for the calibration level.
    pub calibration: Option<CameraCalibration>,
}

/// Agent to coordinator, on the control stream.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub enum AgentMessage {
    Join(Join),
    ClockPing {
        seq: u64,
        agent_sent_ns: u64,
    },
    FrameDone(FrameDone),
    LevelDone {
        level: u32,
        cameras: Vec<CameraLevel>,
    },
    /// The agent cannot go on (a camera lost, a bad schedule); it says why.
    Error {
        message: String,
    },
    /// Instead of a join, the first message of a projector host: a simulated
    /// projector (`display.driver = "network"`) that shows what the
    /// coordinator schedules. It receives the welcome (camera_indices empty),
    /// then every `Level`, `Frame` (each showing, retakes included), `EndLevel`,
    /// `Finish`/`Abort` the agents receive, and sends only `ClockPing` and
    /// `LevelReady`.
    WatchProjector {
        protocol_version: u32,
        /// Must match its certificate and a name in `display.watchers`.
        name: String,
        software: String,
    },
    /// A camera was lost (and is being reopened) or is back. Frames it could
    /// not expose are reported as missed and retaken.
    CameraStatus {
        camera: u32,
        available: bool,
        detail: String,
    },
    /// The `Level` plan of this index has arrived (sent on receipt, by agents
    /// and projector hosts): the coordinator schedules a level's first frame
    /// only once every one of them has the plan.
    LevelReady {
        level: u32,
    },
}

/// What a column blob holds.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum ColumnContent {
    /// T entries of `grid` (see `docs/column-encoding.md`).
    Entries { grid: BlockGrid },
    /// The merged floodlit image as one column (block 0, every pixel).
    Flood,
    /// The camera pipeline's state after the level (opaque), stored to resume.
    State,
}

/// Header of a column stream; the encoded blob follows as a second message.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ColumnHeader {
    pub session_id: u64,
    pub camera: u32,
    pub level: u32,
    pub content: ColumnContent,
    /// Part `part` of `parts` of this camera's level.
    pub part: u32,
    pub parts: u32,
    pub entries: u64,
}

/// Why a message could not be read.
#[derive(Debug, thiserror::Error)]
pub enum WireError {
    #[error("{what} of {len} bytes is over the limit of {limit} bytes")]
    Oversized {
        what: &'static str,
        len: u64,
        limit: u32,
    },
    #[error("{what} truncated: {got} of {expected} bytes arrived before the stream ended")]
    Truncated {
        what: &'static str,
        got: usize,
        expected: usize,
    },
    #[error("malformed {what}: {detail}")]
    Malformed { what: &'static str, detail: String },
    #[error("{what}: stream error: {detail}")]
    Stream { what: &'static str, detail: String },
}

/// Serde of a byte vector as bytes (`#[serde(with = "crate::wire::bytes")]`)
/// rather than as a sequence of `u8`s, which serde makes one call per byte:
/// a checkpoint of 108 KB took 113 us to serialise that way, 1.1 us as bytes.
/// Postcard writes both alike (a varint length, then the bytes), so nothing
/// written or sent before reads differently.
pub mod bytes {
    use serde::{Deserializer, Serializer};

    pub fn serialize<S: Serializer>(v: &[u8], s: S) -> Result<S::Ok, S::Error> {
        s.serialize_bytes(v)
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Vec<u8>, D::Error> {
        struct Bytes;
        impl<'de> serde::de::Visitor<'de> for Bytes {
            type Value = Vec<u8>;
            fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                f.write_str("bytes")
            }
            fn visit_bytes<E>(self, v: &[u8]) -> Result<Vec<u8>, E> {
                Ok(v.to_vec())
            }
            fn visit_byte_buf<E>(self, v: Vec<u8>) -> Result<Vec<u8>, E> {
                Ok(v)
            }
            fn visit_seq<A: serde::de::SeqAccess<'de>>(
                self,
                mut seq: A,
            ) -> Result<Vec<u8>, A::Error> {
                let mut out = Vec::with_capacity(seq.size_hint().unwrap_or(0).min(1 << 20));
                while let Some(b) = seq.next_element()? {
                    out.push(b);
                }
                Ok(out)
            }
        }
        d.deserialize_byte_buf(Bytes)
    }
}

/// Encodes a message with its length prefix.
pub fn encode<T: Serialize>(msg: &T) -> Vec<u8> {
    let mut out = vec![0u8; 4];
    out = postcard::to_extend(msg, out).expect("postcard encodes into a Vec");
    let len = (out.len() - 4) as u32;
    out[..4].copy_from_slice(&len.to_le_bytes());
    out
}

/// Checks a length prefix against a limit.
pub fn check_len(what: &'static str, prefix: [u8; 4], limit: u32) -> Result<usize, WireError> {
    let len = u32::from_le_bytes(prefix);
    if len > limit {
        return Err(WireError::Oversized {
            what,
            len: len as u64,
            limit,
        });
    }
    Ok(len as usize)
}

/// Decodes a message body (without its prefix); trailing bytes are an error.
pub fn decode<T: DeserializeOwned>(what: &'static str, body: &[u8]) -> Result<T, WireError> {
    let (msg, rest) = postcard::take_from_bytes(body).map_err(|e| WireError::Malformed {
        what,
        detail: e.to_string(),
    })?;
    if !rest.is_empty() {
        return Err(WireError::Malformed {
            what,
            detail: format!("{} bytes after the end of the message", rest.len()),
        });
    }
    Ok(msg)
}

/// Decodes one whole framed message from a buffer (tests, fuzzing).
pub fn decode_framed<T: DeserializeOwned>(
    what: &'static str,
    bytes: &[u8],
    limit: u32,
) -> Result<T, WireError> {
    if bytes.len() < 4 {
        return Err(WireError::Truncated {
            what,
            got: bytes.len(),
            expected: 4,
        });
    }
    let len = check_len(what, bytes[..4].try_into().unwrap(), limit)?;
    let body = &bytes[4..];
    if body.len() < len {
        return Err(WireError::Truncated {
            what,
            got: body.len(),
            expected: len,
        });
    }
    decode(what, &body[..len])
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::BlockGrid;

    /// Bytes as bytes are written as a sequence of `u8`s was, and each reads
    /// the other.
    #[test]
    fn byte_vectors_as_bytes_keep_the_sequences_encoding() {
        #[derive(Serialize, Deserialize, PartialEq, Debug)]
        struct Seq {
            a: u32,
            v: Vec<u8>,
        }
        #[derive(Serialize, Deserialize, PartialEq, Debug)]
        struct Bytes {
            a: u32,
            #[serde(with = "bytes")]
            v: Vec<u8>,
        }
        for n in [0usize, 1, 127, 128, 300, 70_000] {
            let v: Vec<u8> = (0..n).map(|i| (i * 31 % 251) as u8).collect();
            let seq = postcard::to_allocvec(&Seq { a: 9, v: v.clone() }).unwrap();
            let bytes = postcard::to_allocvec(&Bytes { a: 9, v: v.clone() }).unwrap();
            assert_eq!(seq, bytes, "{n}");
            let back: Bytes = postcard::from_bytes(&seq).unwrap();
            assert_eq!(back.v, v);
            let back: Seq = postcard::from_bytes(&bytes).unwrap();
            assert_eq!(back.v, v);
            // A text format reads its own writing too.
            let json = serde_json::to_string(&Bytes { a: 9, v: v.clone() }).unwrap();
            assert_eq!(serde_json::from_str::<Bytes>(&json).unwrap().v, v);
        }
    }

    fn sample() -> Vec<CoordinatorMessage> {
        vec![
            CoordinatorMessage::Level(LevelPlan {
                index: 3,
                grid: BlockGrid::Quad { level: 4 },
                frames: vec![Pattern::Blocks {
                    grid: BlockGrid::Quad { level: 4 },
                    ids: vec![1, 5, 200],
                }],
                last: false,
            }),
            CoordinatorMessage::Frame(FrameSchedule {
                frame_id: 7,
                attempt: 0,
                kind: FrameKind::Level { level: 3, index: 0 },
                pattern: None,
                exposures_us: vec![1000, 4000],
                gain: 1.0,
                display_start_ns: 1_700_000_000_000_000_000,
                window_ns: 6_000_000,
            }),
            CoordinatorMessage::Abort {
                reason: "agent-1 vanished".into(),
            },
        ]
    }

    #[test]
    fn messages_round_trip_through_framing() {
        for m in sample() {
            let bytes = encode(&m);
            assert_eq!(
                u32::from_le_bytes(bytes[..4].try_into().unwrap()) as usize,
                bytes.len() - 4
            );
            let back: CoordinatorMessage =
                decode_framed("control message", &bytes, MAX_CONTROL_MESSAGE).unwrap();
            assert_eq!(back, m);
        }
    }

    #[test]
    fn level_ready_is_variant_seven_as_documented() {
        // docs/protocol.md: `LevelReady` [7] { level }, postcard: the variant
        // index then the level, both varints, behind the u32 length.
        let m = AgentMessage::LevelReady { level: 300 };
        let bytes = encode(&m);
        assert_eq!(bytes, [3, 0, 0, 0, 7, 0xAC, 0x02]);
        let back: AgentMessage = decode_framed("control message", &bytes, 64).unwrap();
        assert!(matches!(back, AgentMessage::LevelReady { level: 300 }));
    }

    #[test]
    fn bad_input_is_named() {
        let bytes = encode(&sample()[1]);
        for cut in 0..bytes.len() {
            let e = decode_framed::<CoordinatorMessage>("control message", &bytes[..cut], 1 << 20)
                .unwrap_err();
            assert!(
                matches!(e, WireError::Truncated { .. }),
                "cut at {cut}: {e}"
            );
        }
        let e = decode_framed::<CoordinatorMessage>("control message", &bytes, 8).unwrap_err();
        assert!(e.to_string().contains("over the limit of 8 bytes"), "{e}");
        // An unknown enum variant (append-only enums: a newer peer) is malformed.
        let garbage = [2u8, 0, 0, 0, 0xEE, 0x01];
        let e =
            decode_framed::<CoordinatorMessage>("control message", &garbage, 1 << 20).unwrap_err();
        assert!(
            e.to_string().starts_with("malformed control message"),
            "{e}"
        );
        // Trailing bytes inside the declared length.
        let mut long = bytes.clone();
        long.push(0);
        let n = (long.len() - 4) as u32;
        long[..4].copy_from_slice(&n.to_le_bytes());
        let e = decode_framed::<CoordinatorMessage>("control message", &long, 1 << 20).unwrap_err();
        assert!(e.to_string().contains("1 bytes after the end"), "{e}");
    }
}
