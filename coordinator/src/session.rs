//! The networked capture session: the QUIC server that admits node agents, and
//! the capture that drives them frame by frame.
//!
//! One task per connection reads the agent's control stream and its column
//! streams and turns them into [`Event`]s; the session task alone owns the
//! planner, the schedule and the store, so there are no locks on the capture
//! state. A bad message closes only the connection it came on, with the reason
//! as the close reason. An agent lost during the capture pauses the schedule:
//! when it rejoins (a new connection with its certificate), it gets its
//! cameras' stored state, the current level's plan and every frame of the
//! level again, shown for it alone; if it does not come back within
//! `network.rejoin_timeout_s`, the capture stops with an error naming it
//! (everything acknowledged is already durable in the store).

use anyhow::{anyhow, bail, Context, Result};
use common::acquisition::{LevelEntries, LevelPlan, LevelSummary, Rgb, TransportEntry};
use common::brackets::BracketPlanner;
use common::capture::{CaptureStats, LevelStats};
use common::column::{self, DecodeLimits, ValueFormat};
use common::config::{DisplayDriver, RigConfig, View};
use common::geometry::BlockGrid;
use common::net::{self, Liveness, RigPki};
use common::pattern::Pattern;
use common::store::{
    CaptureInfo, LevelProgress, LevelWrite, StagedLevels, Store, StoreError, StoredCamera,
    SubviewOf,
};
use common::transport::LevelMatrix;
use common::wire::{
    close, AgentMessage, CameraLevel, ColumnContent, ColumnHeader, CoordinatorMessage, FrameKind,
    FrameSchedule, Welcome, CALIBRATION_LEVEL, MAX_COLUMN_BLOB, MAX_COLUMN_HEADER,
    MAX_CONTROL_MESSAGE, MAX_ENTRIES_PER_BLOB, PROTOCOL_VERSION,
};
use serde::Serialize;
use std::collections::{BTreeMap, HashMap, HashSet, VecDeque};
use std::net::SocketAddr;
use std::path::Path;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use tokio::sync::{mpsc, oneshot};
use tracing::{debug, info, warn};

/// Largest join message.
const MAX_JOIN_MESSAGE: u32 = 64 << 10;
/// Time a new connection has to send its join.
const JOIN_WAIT: Duration = Duration::from_secs(10);

/// When one camera exposed one frame.
#[derive(Clone, Debug, Serialize)]
pub struct ExposureTiming {
    pub agent: String,
    pub camera: u32,
    pub start_ns: u64,
    pub end_ns: u64,
    /// The camera's own timestamp of each frame (devices only).
    pub device_timestamps_ns: Vec<u64>,
}

/// One showing of one frame: its display window and the exposures in it.
#[derive(Clone, Debug, Serialize)]
pub struct FrameTiming {
    pub frame_id: u64,
    pub attempt: u32,
    pub kind: String,
    pub level: Option<u32>,
    pub index: Option<u32>,
    pub display_start_ns: u64,
    pub window_ns: u64,
    /// The bracket, microseconds.
    pub exposures_us: Vec<u32>,
    pub exposures: Vec<ExposureTiming>,
    /// Agents that exposed outside the window (the frame was retaken for them).
    pub missed_by: Vec<String>,
    /// When the coordinator's own projector (`display.driver = "window"`) had
    /// the pattern on screen (the X server done drawing it).
    pub presented_ns: Option<u64>,
}

/// A camera an agent lost, or got back.
#[derive(Clone, Debug, Serialize)]
pub struct CameraEvent {
    pub agent: String,
    pub camera: u32,
    pub available: bool,
    pub detail: String,
    pub at_ns: u64,
}

/// T columns received.
#[derive(Clone, Debug, Default, Serialize)]
pub struct Ingest {
    pub blobs: u64,
    pub bytes: u64,
    pub entries: u64,
    /// Time spent decoding blobs (on the connection tasks).
    pub decode_s: f64,
    /// Time spent writing levels to the store (fsync included).
    pub store_s: f64,
}

/// An agent lost during the capture that came back.
#[derive(Clone, Debug, Serialize)]
pub struct Rejoin {
    pub agent: String,
    /// Why its connection ended.
    pub reason: String,
    /// Where the capture was ("level 3", "calibration").
    pub during: String,
    /// From the loss being noticed to its new connection being admitted.
    pub away_s: f64,
    /// Frame showings repeated for it (the current level's, so far).
    pub replayed: usize,
}

/// What a session did.
#[derive(Debug)]
pub struct Outcome {
    pub stats: CaptureStats,
    pub frames: Vec<FrameTiming>,
    /// Sum over frame showings of the bracket's exposure plus readout.
    pub camera_bound_s: f64,
    pub ingest: Ingest,
    pub agents: Vec<String>,
    pub camera_events: Vec<CameraEvent>,
    pub rejoins: Vec<Rejoin>,
}

struct Shared {
    cfg: RigConfig,
    /// The stored cameras (cameras and sub-views).
    views: Vec<View>,
    rig_toml: String,
    session_id: u64,
    /// Who is connected: name -> (link id, connection). A new connection of a
    /// connected agent supersedes the old one.
    joined: Mutex<HashMap<String, (u64, quinn::Connection)>>,
    /// Link ids, one per admitted connection: events of a superseded
    /// connection are told apart from the current one's.
    links: AtomicU64,
    /// Set when the capture has finished and `Finish` goes out: the agents'
    /// disconnections that follow are the expected end, not news.
    finished: AtomicBool,
}

/// A joined agent (or projector host), as the session sees it.
struct AgentLink {
    name: String,
    cameras: Vec<u32>,
    /// A projector host (`display.watchers`), not an agent.
    watcher: bool,
    /// Some camera takes real exposure time (a device driver, not `sim`).
    real_cameras: bool,
    tx: mpsc::UnboundedSender<CoordinatorMessage>,
    conn: quinn::Connection,
    link: u64,
}

/// Who a connection is, once its first message is accepted.
struct Admitted {
    name: String,
    cameras: Vec<u32>,
    watcher: bool,
    real_cameras: bool,
    link: u64,
    send: quinn::SendStream,
    recv: quinn::RecvStream,
}

enum Event {
    Joined(AgentLink),
    Message {
        agent: String,
        link: u64,
        msg: AgentMessage,
    },
    Columns {
        agent: String,
        link: u64,
        header: ColumnHeader,
        payload: Payload,
        bytes: usize,
        decode_s: f64,
    },
    Lost {
        agent: String,
        link: u64,
        reason: String,
    },
}

/// Whether a capture starts a new store or continues an interrupted one.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum StoreMode {
    Create,
    Resume,
    /// Add this capture's cameras to a complete store (a camera moved to a new
    /// pose; the paper's gantry).
    Append,
}

/// Opens the store a capture writes: a new one, or an interrupted one whose
/// capture matches `cfg`, cut back to the last level every camera stored.
pub fn open_store(
    cfg: &RigConfig,
    rig_toml: &str,
    dir: &Path,
    mode: StoreMode,
) -> Result<(Store, usize)> {
    let poses = cfg.scene_params().cameras;
    let cams: Vec<StoredCamera> = cfg
        .views()
        .into_iter()
        .zip(poses)
        .map(|(v, s)| {
            let physical = &cfg.cameras[v.camera];
            StoredCamera {
                pose: v.pose.clone().or(Some(s.pose)),
                subview: physical.subviews.map(|_| SubviewOf {
                    camera: physical.name.clone(),
                    x: v.x,
                    y: v.y,
                }),
                ..StoredCamera::new(v.name, v.width, v.height)
            }
        })
        .collect();
    if mode == StoreMode::Create {
        let store = Store::create(dir, cfg.projector_size(), &cams, rig_toml.to_string())?;
        return Ok((store, 0));
    }
    let mut store = Store::open(dir)?;
    if mode == StoreMode::Append {
        if store.manifest.projector != cfg.projector_size() {
            bail!(
                "{}: the store's projector is {}x{}, this rig's {}x{}: an appended capture shares the projector",
                dir.display(),
                store.manifest.projector.width,
                store.manifest.projector.height,
                cfg.projector.width,
                cfg.projector.height
            );
        }
        let first = store.append_capture(&cams, rig_toml.to_string())?;
        info!(
            first,
            cameras = cams.len(),
            "appending a capture to the store"
        );
        return Ok((store, first));
    }
    if store.manifest.complete {
        bail!(
            "{}: the capture in this store is complete; nothing to resume",
            dir.display()
        );
    }
    let (first, stored_toml) = store.latest_capture();
    let stored = RigConfig::parse(stored_toml, &dir.join("manifest.json"))
        .context("the store's rig config")?;
    let same = stored.projector == cfg.projector
        && stored.cameras == cfg.cameras
        && stored.capture == cfg.capture
        && stored.scene == cfg.scene
        && stored.sensor == cfg.sensor;
    if !same {
        bail!(
            "{}: the store was captured with another rig (projector, cameras, capture, scene or sensor differ); resume with its own config (leave out --config)",
            dir.display()
        );
    }
    store.truncate_to_progress()?;
    Ok((store, first))
}

/// Runs a capture of `cfg` into the store at `store_dir` (new, or resumed).
/// `listening` receives the bound address once the endpoint is up.
pub async fn capture(
    cfg: RigConfig,
    store_dir: &Path,
    mode: StoreMode,
    listening: Option<oneshot::Sender<SocketAddr>>,
) -> Result<Outcome> {
    if cfg.agents.is_empty() {
        bail!("the rig config lists no [[agents]]: a capture needs at least one node agent");
    }
    let rig_toml = cfg.to_toml();
    let (store, first_camera) = open_store(&cfg, &rig_toml, store_dir, mode)?;
    let pki = RigPki::new(&cfg.network.pki);
    let liveness = Liveness {
        keep_alive: Duration::from_millis(cfg.network.keep_alive_ms),
        idle_timeout: Duration::from_millis(cfg.network.idle_timeout_ms),
    };
    let server = net::server_config(
        &pki.ca_cert(),
        &pki.coordinator_cert(),
        &pki.coordinator_key(),
        liveness,
    )
    .with_context(|| format!("the rig PKI in {}", pki.dir.display()))?;
    let listen: SocketAddr = cfg.network.listen.parse()?;
    let endpoint =
        net::endpoint(listen, Some(server)).with_context(|| format!("listening on {listen}"))?;
    let addr = endpoint.local_addr()?;
    info!("listening on {addr} for agents {:?}", agent_names(&cfg));
    if let Some(tx) = listening {
        let _ = tx.send(addr);
    }
    let shared = Arc::new(Shared {
        views: cfg.views(),
        rig_toml,
        session_id: net::now_ns(),
        joined: Mutex::new(HashMap::new()),
        links: AtomicU64::new(1),
        finished: AtomicBool::new(false),
        cfg,
    });
    let (ev_tx, ev_rx) = mpsc::unbounded_channel();
    let acceptor = {
        let endpoint = endpoint.clone();
        let shared = shared.clone();
        tokio::spawn(async move {
            while let Some(incoming) = endpoint.accept().await {
                tokio::spawn(connection(incoming, shared.clone(), ev_tx.clone()));
            }
        })
    };
    let mut session = Session::new(shared, ev_rx, store, first_camera);
    let result = session.run().await;
    match &result {
        Ok(_) => {
            session.shared.finished.store(true, Ordering::Relaxed);
            session.broadcast(CoordinatorMessage::Finish)
        }
        Err(e) => session.broadcast(CoordinatorMessage::Abort {
            reason: format!("{e:#}"),
        }),
    }
    // Let the last messages go out before the endpoint closes.
    let _ = tokio::time::timeout(Duration::from_secs(2), async {
        for a in session.agents.values().chain(session.watchers.values()) {
            let _ = a.conn.closed().await;
        }
    })
    .await;
    acceptor.abort();
    endpoint.close(close::DONE.into(), b"capture over");
    let _ = tokio::time::timeout(Duration::from_secs(1), endpoint.wait_idle()).await;
    result
}

fn unix_s() -> f64 {
    net::now_ns() as f64 * 1e-9
}

fn agent_names(cfg: &RigConfig) -> Vec<String> {
    cfg.agents.iter().map(|a| a.name.clone()).collect()
}

// ---------------------------------------------------------------------------
// Connections

async fn connection(
    incoming: quinn::Incoming,
    shared: Arc<Shared>,
    events: mpsc::UnboundedSender<Event>,
) {
    let remote = incoming.remote_address();
    let conn = match incoming.await {
        Ok(c) => c,
        Err(e) => {
            warn!(%remote, "connection refused during the TLS handshake: {e}");
            return;
        }
    };
    let mut a = match join(&conn, &shared).await {
        Ok(j) => j,
        Err(reason) => {
            warn!(%remote, "join refused: {reason}");
            conn.close(close::REFUSED.into(), reason.as_bytes());
            return;
        }
    };
    // Columns come per stored camera: the views of the agent's cameras.
    a.cameras = a
        .cameras
        .iter()
        .flat_map(|&c| shared.cfg.views_of(c as usize))
        .collect();
    if a.watcher {
        info!(%remote, host = %a.name, "projector host joined");
    } else {
        info!(%remote, agent = %a.name, cameras = ?a.cameras, "agent joined");
    }
    serve(conn, shared, events, a).await;
}

/// Reads and checks the join; answers with the welcome.
async fn join(conn: &quinn::Connection, shared: &Shared) -> Result<Admitted, String> {
    let (mut send, mut recv) = tokio::time::timeout(JOIN_WAIT, conn.accept_bi())
        .await
        .map_err(|_| format!("no control stream within {JOIN_WAIT:?}"))?
        .map_err(|e| e.to_string())?;
    let msg = tokio::time::timeout(
        JOIN_WAIT,
        net::read_message::<AgentMessage>(&mut recv, "join message", MAX_JOIN_MESSAGE),
    )
    .await
    .map_err(|_| format!("no join message within {JOIN_WAIT:?}"))?
    .map_err(|e| e.to_string())?;
    let join = match msg {
        Some(AgentMessage::Join(j)) => j,
        Some(AgentMessage::WatchProjector {
            protocol_version,
            name,
            ..
        }) => return watch(conn, shared, protocol_version, name, send, recv).await,
        Some(other) => return Err(format!("expected a join message first, got {other:?}")),
        None => return Err("the control stream ended before the join message".into()),
    };
    if join.protocol_version != PROTOCOL_VERSION {
        return reject(
            &mut send,
            format!(
                "protocol version {}, this coordinator speaks {PROTOCOL_VERSION}",
                join.protocol_version
            ),
        )
        .await;
    }
    let cfg = &shared.cfg;
    let Some(entry) = cfg.agents.iter().find(|a| a.name == join.agent) else {
        return reject(
            &mut send,
            format!(
                "agent '{}' is not in the rig config (it lists {:?})",
                join.agent,
                agent_names(cfg)
            ),
        )
        .await;
    };
    if let Err(e) = net::peer_is(conn, &join.agent) {
        return reject(&mut send, format!("agent '{}': {e}", join.agent)).await;
    }
    let declared: HashSet<&str> = join.cameras.iter().map(|c| c.name.as_str()).collect();
    let expected: HashSet<&str> = entry.cameras.iter().map(|c| c.as_str()).collect();
    if declared != expected || declared.len() != join.cameras.len() {
        return reject(
            &mut send,
            format!(
                "agent '{}' declares cameras {:?}, the rig config gives it {:?}",
                join.agent,
                join.cameras.iter().map(|c| &c.name).collect::<Vec<_>>(),
                entry.cameras
            ),
        )
        .await;
    }
    let mut indices = Vec::new();
    for c in &join.cameras {
        let i = cfg
            .camera_index(&c.name)
            .expect("checked against the config");
        let want = &cfg.cameras[i];
        if (c.width, c.height) != (want.width, want.height) {
            return reject(
                &mut send,
                format!(
                    "camera '{}' is {}x{}, the rig config says {}x{}",
                    c.name, c.width, c.height, want.width, want.height
                ),
            )
            .await;
        }
        indices.push(i as u32);
    }
    let link = shared.links.fetch_add(1, Ordering::Relaxed);
    let old = shared
        .joined
        .lock()
        .unwrap()
        .insert(join.agent.clone(), (link, conn.clone()));
    if let Some((_, old)) = old {
        // The same certificate again: a restarted agent whose old connection
        // has not timed out yet. The new one wins.
        info!(agent = %join.agent, "connected again: closing its previous connection");
        old.close(
            close::SUPERSEDED.into(),
            b"superseded by a new connection of this agent",
        );
    }
    let welcome = CoordinatorMessage::Welcome(Welcome {
        protocol_version: PROTOCOL_VERSION,
        session_id: shared.session_id,
        rig_config: shared.rig_toml.clone(),
        camera_indices: indices.clone(),
        values: ValueFormat::F16,
    });
    if let Err(e) = net::write_message(&mut send, &welcome).await {
        forget(shared, &join.agent, link);
        return Err(e.to_string());
    }
    Ok(Admitted {
        real_cameras: join.cameras.iter().any(|c| c.driver != "sim"),
        name: join.agent,
        cameras: indices,
        watcher: false,
        link,
        send,
        recv,
    })
}

/// Admits a projector host listed in `display.watchers`.
async fn watch(
    conn: &quinn::Connection,
    shared: &Shared,
    protocol_version: u32,
    name: String,
    mut send: quinn::SendStream,
    recv: quinn::RecvStream,
) -> Result<Admitted, String> {
    if protocol_version != PROTOCOL_VERSION {
        return reject(
            &mut send,
            format!(
                "protocol version {protocol_version}, this coordinator speaks {PROTOCOL_VERSION}"
            ),
        )
        .await;
    }
    let cfg = &shared.cfg;
    if !cfg.display.watchers.contains(&name) {
        return reject(
            &mut send,
            format!(
                "projector host '{name}' is not in display.watchers (it lists {:?})",
                cfg.display.watchers
            ),
        )
        .await;
    }
    if let Err(e) = net::peer_is(conn, &name) {
        return reject(&mut send, format!("projector host '{name}': {e}")).await;
    }
    let link = shared.links.fetch_add(1, Ordering::Relaxed);
    let taken = {
        let mut joined = shared.joined.lock().unwrap();
        let taken = joined.contains_key(&name);
        if !taken {
            joined.insert(name.clone(), (link, conn.clone()));
        }
        taken
    };
    if taken {
        return reject(&mut send, format!("'{name}' is already connected")).await;
    }
    let welcome = CoordinatorMessage::Welcome(Welcome {
        protocol_version: PROTOCOL_VERSION,
        session_id: shared.session_id,
        rig_config: shared.rig_toml.clone(),
        camera_indices: Vec::new(),
        values: ValueFormat::F16,
    });
    if let Err(e) = net::write_message(&mut send, &welcome).await {
        forget(shared, &name, link);
        return Err(e.to_string());
    }
    Ok(Admitted {
        name,
        cameras: Vec::new(),
        watcher: true,
        real_cameras: false,
        link,
        send,
        recv,
    })
}

/// Forgets a connection, unless a newer one of the same peer replaced it.
fn forget(shared: &Shared, name: &str, link: u64) {
    let mut joined = shared.joined.lock().unwrap();
    if joined.get(name).is_some_and(|(l, _)| *l == link) {
        joined.remove(name);
    }
}

/// Tells a refused agent why, then fails the join with the same reason.
async fn reject(send: &mut quinn::SendStream, reason: String) -> Result<Admitted, String> {
    let _ = net::write_message(
        send,
        &CoordinatorMessage::Reject {
            reason: reason.clone(),
        },
    )
    .await;
    let _ = send.finish();
    Err(reason)
}

/// Serves a joined agent until its connection ends.
async fn serve(
    conn: quinn::Connection,
    shared: Arc<Shared>,
    events: mpsc::UnboundedSender<Event>,
    a: Admitted,
) {
    let Admitted {
        name,
        cameras,
        watcher,
        real_cameras,
        link,
        mut send,
        mut recv,
    } = a;
    let (tx, mut rx) = mpsc::unbounded_channel::<CoordinatorMessage>();
    let writer = tokio::spawn(async move {
        while let Some(m) = rx.recv().await {
            if net::write_message(&mut send, &m).await.is_err() {
                break;
            }
        }
        let _ = send.finish();
    });
    let _ = events.send(Event::Joined(AgentLink {
        name: name.clone(),
        cameras: cameras.clone(),
        watcher,
        real_cameras,
        tx: tx.clone(),
        conn: conn.clone(),
        link,
    }));
    let columns = tokio::spawn(column_streams(
        conn.clone(),
        shared.clone(),
        events.clone(),
        (name.clone(), link),
        cameras,
    ));
    let reason = loop {
        let msg = tokio::select! {
            m = net::read_message::<AgentMessage>(&mut recv, "control message", MAX_CONTROL_MESSAGE) => m,
            r = conn.closed() => break r.to_string(),
        };
        match msg {
            Ok(Some(AgentMessage::ClockPing { seq, agent_sent_ns })) => {
                let _ = tx.send(CoordinatorMessage::ClockPong {
                    seq,
                    agent_sent_ns,
                    coordinator_ns: net::now_ns(),
                });
            }
            Ok(Some(AgentMessage::Join(_) | AgentMessage::WatchProjector { .. })) => {
                break "a second join on the same connection".into()
            }
            Ok(Some(msg)) if watcher && !matches!(msg, AgentMessage::LevelReady { .. }) => {
                break format!("a projector host sent {msg:?}, which only agents send")
            }
            Ok(Some(msg)) => {
                let _ = events.send(Event::Message {
                    agent: name.clone(),
                    link,
                    msg,
                });
            }
            Ok(None) => break "the agent closed its control stream".into(),
            Err(e) => break e.to_string(),
        }
    };
    let clean = matches!(
        conn.close_reason(),
        Some(quinn::ConnectionError::ApplicationClosed(ref a)) if u64::from(a.error_code) == u64::from(close::DONE)
    );
    if shared.finished.load(Ordering::Relaxed) {
        // The capture is over: each agent closes as it reads `Finish` (and
        // which of the connection's ends reports it first varies).
        debug!(agent = %name, "disconnected after the capture: {reason}");
    } else if clean {
        info!(agent = %name, "disconnected: {reason}");
    } else {
        warn!(agent = %name, "connection closed: {reason}");
    }
    conn.close(close::CONTROL.into(), reason.as_bytes());
    columns.abort();
    writer.abort();
    forget(&shared, &name, link);
    let _ = events.send(Event::Lost {
        agent: name,
        link,
        reason,
    });
}

async fn column_streams(
    conn: quinn::Connection,
    shared: Arc<Shared>,
    events: mpsc::UnboundedSender<Event>,
    (name, link): (String, u64),
    cameras: Vec<u32>,
) {
    while let Ok(mut recv) = conn.accept_uni().await {
        let (conn, shared, events, name, cameras) = (
            conn.clone(),
            shared.clone(),
            events.clone(),
            name.clone(),
            cameras.clone(),
        );
        tokio::spawn(async move {
            match column_stream(&mut recv, &shared, &name, &cameras).await {
                Ok((header, payload, bytes, decode_s)) => {
                    let _ = events.send(Event::Columns {
                        agent: name,
                        link,
                        header,
                        payload,
                        bytes,
                        decode_s,
                    });
                }
                Err(reason) => {
                    warn!(agent = %name, "column stream refused: {reason}");
                    conn.close(close::COLUMNS.into(), reason.as_bytes());
                }
            }
        });
    }
}

/// Column blobs of up to this many entries are decoded on the stream's task
/// (under 0.2 ms of a worker at the codec bench's 45-64M entries a second,
/// derived, not timed here), larger ones on the blocking pool.
const INLINE_DECODE_ENTRIES: u64 = 8192;

/// Reads, checks and decodes one column stream.
async fn column_stream(
    recv: &mut quinn::RecvStream,
    shared: &Shared,
    name: &str,
    cameras: &[u32],
) -> Result<(ColumnHeader, Payload, usize, f64), String> {
    let header: ColumnHeader = net::read_message(recv, "column header", MAX_COLUMN_HEADER)
        .await
        .map_err(|e| e.to_string())?
        .ok_or("a column stream without a header")?;
    if header.session_id != shared.session_id {
        return Err(format!(
            "columns of session {}, this is session {}",
            header.session_id, shared.session_id
        ));
    }
    if !cameras.contains(&header.camera) {
        return Err(format!(
            "agent '{name}' sent columns for camera {}, which it did not declare (it drives {cameras:?})",
            header.camera
        ));
    }
    if header.parts == 0
        || header.part >= header.parts
        || header.entries > MAX_ENTRIES_PER_BLOB as u64
    {
        return Err(format!(
            "column header part {} of {}, {} entries: out of range",
            header.part, header.parts, header.entries
        ));
    }
    let cfg = &shared.cfg;
    let p = cfg.projector_size();
    let blocks = match header.content {
        ColumnContent::Flood => 1,
        ColumnContent::State => {
            let blob = net::read_blob(recv, "state blob", MAX_COLUMN_BLOB)
                .await
                .map_err(|e| e.to_string())?
                .ok_or("a state stream without its blob")?;
            let bytes = blob.len();
            return Ok((header, Payload::State(blob), bytes, 0.0));
        }
        ColumnContent::Entries { grid } => {
            let ok = match grid {
                BlockGrid::Quad { level } => level <= p.finest_level(),
                BlockGrid::Square { size } => size > 0,
            };
            if !ok {
                return Err(format!(
                    "columns on grid {grid:?}, which this projector has not"
                ));
            }
            grid.id_count(p).min(u32::MAX as u64) as u32
        }
    };
    let cam = &shared.views[header.camera as usize];
    let limits = DecodeLimits {
        blocks,
        pixels: cam.width * cam.height,
        max_entries: header.entries as usize,
    };
    let blob = net::read_blob(recv, "column blob", MAX_COLUMN_BLOB)
        .await
        .map_err(|e| e.to_string())?
        .ok_or("a column stream without its blob")?;
    let bytes = blob.len();
    let t = Instant::now();
    // A small blob is decoded here: handed to the blocking pool, each of the
    // 16 agents' level ends waited for a pool thread to be scheduled (their
    // entries reached the session 2-4 ms after their checkpoints, which came
    // on the same connection behind them). A large one would hold this worker.
    let decoded = if header.entries <= INLINE_DECODE_ENTRIES {
        column::decode(&blob, &limits)
    } else {
        tokio::task::spawn_blocking(move || column::decode(&blob, &limits))
            .await
            .map_err(|e| e.to_string())?
    };
    let entries = decoded.map_err(|e| {
        format!(
            "column blob of camera {} level {}: {e}",
            header.camera, header.level
        )
    })?;
    if entries.len() as u64 != header.entries {
        return Err(format!(
            "column blob holds {} entries, its header says {}",
            entries.len(),
            header.entries
        ));
    }
    Ok((
        header,
        Payload::Entries(entries),
        bytes,
        t.elapsed().as_secs_f64(),
    ))
}

/// What a column stream carried.
enum Payload {
    Entries(Vec<TransportEntry>),
    State(Vec<u8>),
}

// ---------------------------------------------------------------------------
// The session

/// A level's files being written on a thread of their own, and then the
/// manifest naming them (with the level's progress entry, which the thread
/// waits for); the level is recorded in memory and acknowledged when both
/// are durable.
struct Storing {
    /// The level's files staged and written durably, then the manifest, and
    /// the seconds taken.
    job: std::thread::JoinHandle<(Result<StagedLevels, StoreError>, f64)>,
    /// To the thread: the level's progress entry, the capture's description
    /// and whether the capture is complete with it, once (dropped unsent: the
    /// manifest without them).
    to_job: Option<std::sync::mpsc::Sender<(Recorded, CaptureInfo)>>,
    /// What was recorded for the level, and what was sent.
    progress: Option<Recorded>,
    sent: Option<Recorded>,
    /// (agent, level, camera) to acknowledge.
    acks: Vec<(String, u32, u32)>,
}

/// A level's progress entry, and whether the capture is complete with it
/// (its last level, with nothing to do after it: the manifest that names the
/// level says so too, one replacement and its fsyncs fewer at the end).
#[derive(Clone, PartialEq)]
struct Recorded {
    progress: LevelProgress,
    complete: bool,
}

/// What a showing again gets beyond a first showing: its lead doubled
/// `lead_shift` times (a late schedule is the usual cause of a miss), and
/// at least `least_slack_us` of slack.
#[derive(Clone, Copy, Default)]
struct Room {
    lead_shift: u32,
    least_slack_us: u64,
}

/// A frame on its way: shown, waiting for the agents' reports.
struct InFlight {
    schedule: FrameSchedule,
    waiting: HashSet<String>,
    timing: usize,
    /// When the cameras should be done: the window's end less its slack.
    planned_end_ns: u64,
    /// Agents that missed this showing's window, and how many times each has
    /// missed the frame: shown the frame again together once every agent has
    /// reported this showing (a host stall makes many agents miss the same
    /// window; one retake each would cost a window each).
    missed: Vec<(String, u32)>,
    /// The latest of the agents' overruns reported so far (microseconds).
    overrun_us: u64,
    /// Whether its overrun is kept by the slack (`Slack`): only a first
    /// showing scheduled behind another in flight. One scheduled with none
    /// in flight comes after a pause (a level's first frame, a calibration
    /// step), when the agents are busy with what the pause was for, and a
    /// retake goes to the agents that were late; their lateness measures
    /// that, not the cameras' trigger latency, and a retake carries room of
    /// its own (`retake_slack_us`). In 16-agent captures on 2 cores, 21% of
    /// the levels' first frames and 12% of the calibration's started late
    /// (p90 2.2 ms), and retakes of them 2.6-3 ms late, against 4 of 3840
    /// frames inside the levels; kept, those overruns held the slack of
    /// hundreds of frames at 1.3-3 ms (up to 0.15 s of a 3.4 s capture).
    /// Missed, any showing still widens the slack at once for the next few
    /// (`Slack::missed`): the frames right behind meet the same busy agents.
    /// Without that widening, software triggers missed more windows inside
    /// the levels (118 showings against 86 over eight alternating pairs).
    teaches_slack: bool,
}

/// A frame shown in the current level (or calibration): what a rejoining
/// agent is shown again.
#[derive(Clone)]
struct Logged {
    frame_id: u64,
    kind: FrameKind,
    pattern: Option<Pattern>,
    exposures_us: Vec<u32>,
}

/// Each agent's state, for the progress line: retakes so far, or how long
/// it has been lost.
fn health(
    agents: &BTreeMap<String, AgentLink>,
    away: &BTreeMap<String, Away>,
    retakes: &HashMap<(u64, String), u32>,
) -> String {
    let mut missed: HashMap<&str, usize> = HashMap::new();
    for (_, a) in retakes.keys() {
        *missed.entry(a.as_str()).or_default() += 1;
    }
    let mut parts: Vec<String> = agents
        .keys()
        .map(|a| match missed.get(a.as_str()) {
            Some(n) => format!("{a} ok ({n} retaken)"),
            None => format!("{a} ok"),
        })
        .collect();
    for (a, away) in away {
        parts.push(format!(
            "{a} LOST {:.0} s",
            away.since.elapsed().as_secs_f64()
        ));
    }
    parts.join(", ")
}

/// A lost agent the capture waits for.
struct Away {
    since: Instant,
    reason: String,
    during: String,
}

/// Columns of one camera and level being received.
#[derive(Default)]
struct Incoming {
    parts: HashSet<u32>,
    entries: Vec<TransportEntry>,
    grid: Option<BlockGrid>,
    state: Option<Vec<u8>>,
}

const ENTRIES: u8 = 0;
const FLOOD: u8 = 1;
const STATE: u8 = 2;

fn content_kind(c: ColumnContent) -> u8 {
    match c {
        ColumnContent::Entries { .. } => ENTRIES,
        ColumnContent::Flood => FLOOD,
        ColumnContent::State => STATE,
    }
}

struct Session {
    shared: Arc<Shared>,
    events: mpsc::UnboundedReceiver<Event>,
    agents: BTreeMap<String, AgentLink>,
    /// Projector hosts (`display.driver = "network"`).
    watchers: BTreeMap<String, AgentLink>,
    /// This machine's projector window (`display.driver = "window"`).
    projector: Option<crate::projector::WindowProjector>,
    /// Some agent drives a real camera: display windows hold the whole bracket.
    real_cameras: bool,
    store: Store,
    stats: CaptureStats,
    frames: Vec<FrameTiming>,
    ingest: Ingest,
    camera_bound_s: f64,
    next_frame_id: u64,
    last_end_ns: u64,
    /// LevelDone reports waiting to be consumed, per agent.
    level_done: HashMap<String, (u32, Vec<CameraLevel>)>,
    incoming: HashMap<(u32, u32, u8), Incoming>,
    retakes: HashMap<(u64, String), u32>,
    /// The level being written to the store while the next one is captured.
    storing: Option<Storing>,
    /// The display windows' slack, chosen from the overruns measured.
    slack: crate::slack::Slack,
    /// Store index of this capture's camera 0 (non-zero for an appended capture).
    first_camera: usize,
    camera_events: Vec<CameraEvent>,
    /// Lost agents the capture is paused for.
    away: BTreeMap<String, Away>,
    /// Lost agents that connected again, admitted at the next safe point.
    rejoined: Vec<AgentLink>,
    rejoins: Vec<Rejoin>,
    /// The current level's plan, and its frames shown so far.
    plan: Option<LevelPlan>,
    level_log: Vec<Logged>,
    /// Agents the current level's end was sent to.
    end_sent: HashSet<String>,
    /// Agents and projector hosts that have the current level's plan.
    plan_ready: HashSet<String>,
    /// When the current level's plan was sent.
    plan_sent: Instant,
    /// Agents that get the current level's plan right behind its first
    /// frame's schedule (no projector host needs the plan before the first
    /// window): the first frame is not held back for the plan's bytes or its
    /// `LevelReady`. Empty once sent.
    plan_owed: HashSet<String>,
    /// Showings of each frame so far (retakes and replays count up).
    attempts: HashMap<u64, u32>,
    progress: crate::progress::Progress,
    /// T entries in the store so far.
    entries_stored: u64,
    /// Every calibrated exposure, shortest first: a level frame a camera
    /// saturated at its planned bracket is taken again with these.
    ladder: Vec<u32>,
}

impl Session {
    fn new(
        shared: Arc<Shared>,
        events: mpsc::UnboundedReceiver<Event>,
        store: Store,
        first_camera: usize,
    ) -> Session {
        let timing = &shared.cfg.timing;
        // A retake goes at least twice the lead ahead (`schedule`'s lead_shift).
        let slack = crate::slack::Slack::new(
            timing.initial_slack_us(),
            timing.min_slack_us,
            2 * timing.schedule_lead_us,
        );
        Session {
            shared,
            events,
            agents: BTreeMap::new(),
            watchers: BTreeMap::new(),
            projector: None,
            real_cameras: false,
            store,
            stats: CaptureStats::default(),
            frames: Vec::new(),
            ingest: Ingest::default(),
            camera_bound_s: 0.0,
            next_frame_id: 0,
            last_end_ns: 0,
            level_done: HashMap::new(),
            incoming: HashMap::new(),
            retakes: HashMap::new(),
            slack,
            storing: None,
            first_camera,
            camera_events: Vec::new(),
            away: BTreeMap::new(),
            rejoined: Vec::new(),
            rejoins: Vec::new(),
            plan: None,
            level_log: Vec::new(),
            end_sent: HashSet::new(),
            plan_ready: HashSet::new(),
            plan_sent: Instant::now(),
            plan_owed: HashSet::new(),
            attempts: HashMap::new(),
            progress: Default::default(),
            entries_stored: 0,
            ladder: Vec::new(),
        }
    }

    fn cfg(&self) -> &RigConfig {
        &self.shared.cfg
    }

    /// To every agent and every projector.
    fn broadcast(&self, m: CoordinatorMessage) {
        for a in self.agents.values() {
            let _ = a.tx.send(m.clone());
        }
        self.to_projectors(m);
    }

    /// To the projector hosts and the local projector window.
    fn to_projectors(&self, m: CoordinatorMessage) {
        for w in self.watchers.values() {
            let _ = w.tx.send(m.clone());
        }
        if let Some(p) = &self.projector {
            p.send(m);
        }
    }

    /// Next event, with a deadline.
    async fn next_event(&mut self, deadline: Instant, what: &str) -> Result<Event> {
        match tokio::time::timeout_at(deadline.into(), self.events.recv()).await {
            Ok(Some(e)) => Ok(e),
            Ok(None) => bail!("the server stopped"),
            Err(_) => bail!("timed out waiting for {what}"),
        }
    }

    async fn run(&mut self) -> Result<Outcome> {
        if self.cfg().display.driver == DisplayDriver::Window {
            self.projector = Some(crate::projector::WindowProjector::open(
                &self.cfg().display.window,
                self.cfg().projector_size(),
                self.cfg().timing.settle_us,
            )?);
        }
        self.wait_for_agents().await?;
        self.real_cameras = self.cfg().display.driver != DisplayDriver::Virtual
            || self.agents.values().any(|a| a.real_cameras);
        // A moment for the agents' clock estimates to settle; the capture's
        // wall time starts after it, with the first frame.
        tokio::time::sleep(Duration::from_millis(200)).await;
        let start = Instant::now();
        let history = if self.store.manifest.progress.is_empty() {
            self.store.manifest.capture.started_unix_s = Some(unix_s());
            self.store.manifest.capture.settings = Some(self.cfg().capture.clone());
            Some(vec![self.calibrate().await?])
        } else {
            self.restore()?
        };
        let captured = match history {
            Some(history) => self.levels(history).await,
            None => Ok(()),
        };
        // The last level's write, or (after an error) whatever was captured
        // whole before it: a resumed capture starts from there.
        let settled = self.settle_store();
        captured?;
        settled?;
        if self.cfg().capture.renormalise {
            self.renormalise()?;
        }
        if !self.store.manifest.complete {
            self.store.manifest.capture.finished_unix_s = Some(unix_s());
            self.store.mark_complete()?;
        }
        self.stats.wall_s = start.elapsed().as_secs_f64();
        info!(
            patterns = self.stats.patterns,
            frames = self.stats.frames,
            wall_s = self.stats.wall_s,
            camera_bound_s = self.camera_bound_s,
            "capture complete"
        );
        if let Some(p) = self.projector.take() {
            let presented = p.close();
            for f in &mut self.frames {
                f.presented_ns = presented.get(&(f.frame_id, f.attempt)).copied();
            }
        }
        Ok(Outcome {
            stats: self.stats.clone(),
            frames: std::mem::take(&mut self.frames),
            camera_bound_s: self.camera_bound_s,
            ingest: self.ingest.clone(),
            agents: self.agents.keys().cloned().collect(),
            camera_events: std::mem::take(&mut self.camera_events),
            rejoins: std::mem::take(&mut self.rejoins),
        })
    }

    async fn wait_for_agents(&mut self) -> Result<()> {
        let timeout = Duration::from_secs_f64(self.cfg().network.join_timeout_s);
        let deadline = Instant::now() + timeout;
        let mut listed = agent_names(self.cfg());
        listed.extend(self.cfg().display.watchers.iter().cloned());
        while self.agents.len() + self.watchers.len() < listed.len() {
            let ev = tokio::time::timeout_at(deadline.into(), self.events.recv()).await;
            match ev {
                Ok(Some(Event::Joined(a))) if a.watcher => {
                    self.watchers.insert(a.name.clone(), a);
                }
                // A newer connection replaces an older one.
                Ok(Some(Event::Joined(a))) => {
                    self.agents.insert(a.name.clone(), a);
                }
                Ok(Some(Event::Lost {
                    agent,
                    link,
                    reason,
                })) => {
                    if self.agents.get(&agent).is_some_and(|a| a.link == link)
                        || self.watchers.get(&agent).is_some_and(|a| a.link == link)
                    {
                        warn!(%agent, "left before the capture started: {reason}");
                        self.agents.remove(&agent);
                        self.watchers.remove(&agent);
                    }
                }
                Ok(Some(_)) => {}
                Ok(None) => bail!("the server stopped"),
                Err(_) => {
                    let missing: Vec<&String> = listed
                        .iter()
                        .filter(|n| {
                            !self.agents.contains_key(*n) && !self.watchers.contains_key(*n)
                        })
                        .collect();
                    bail!(
                        "agents {missing:?} did not join within {:.0} s ({} of {} joined: {:?})",
                        timeout.as_secs_f64(),
                        self.agents.len(),
                        listed.len(),
                        self.agents.keys().collect::<Vec<_>>()
                    );
                }
            }
        }
        info!("all {} agents joined", listed.len());
        Ok(())
    }

    /// Whether `link` is the current connection of agent `agent`.
    fn is_current(&self, agent: &str, link: u64) -> bool {
        self.agents.get(agent).is_some_and(|a| a.link == link)
    }

    /// Where the capture is, for reports.
    fn during(&self) -> String {
        match &self.plan {
            Some(p) => format!("level {}", p.index),
            None if self.store.manifest.progress.is_empty() => "calibration".into(),
            None => "between levels".into(),
        }
    }

    /// An agent's connection ended: the schedule pauses for it, and whatever
    /// it sent of the current level is dropped (it is shown the level again).
    fn depart(&mut self, agent: &str, reason: String) {
        let Some(a) = self.agents.remove(agent) else {
            return;
        };
        let wait = self.cfg().network.rejoin_timeout_s;
        warn!(
            %agent,
            "lost during {}: {reason}; the schedule pauses for it (up to {wait} s)",
            self.during()
        );
        self.level_done.remove(agent);
        self.end_sent.remove(agent);
        self.incoming
            .retain(|(camera, _, _), _| !a.cameras.contains(camera));
        self.away.insert(
            agent.to_string(),
            Away {
                since: Instant::now(),
                reason,
                during: self.during(),
            },
        );
    }

    /// Admits the agents that came back: each gets its cameras' last stored
    /// state and the current level's plan. Returns their names; the caller
    /// shows them the level's frames again.
    fn readmit(&mut self) -> Result<Vec<String>> {
        let mut names = Vec::new();
        for a in std::mem::take(&mut self.rejoined) {
            let Some(away) = self.away.remove(&a.name) else {
                continue;
            };
            self.settle_store()?;
            self.restore_agent(&a)?;
            if let Some(plan) = &self.plan {
                let _ = a.tx.send(CoordinatorMessage::Level(plan.clone()));
                self.plan_owed.remove(&a.name);
            }
            let away_s = away.since.elapsed().as_secs_f64();
            info!(
                agent = %a.name,
                away_s = format!("{away_s:.2}"),
                replay = self.level_log.len(),
                "rejoined: showing it the {} again",
                away.during
            );
            self.rejoins.push(Rejoin {
                agent: a.name.clone(),
                reason: away.reason,
                during: away.during,
                away_s,
                replayed: self.level_log.len(),
            });
            names.push(a.name.clone());
            self.agents.insert(a.name.clone(), a);
        }
        Ok(names)
    }

    /// When the wait for the lost agents ends, and the error if it does.
    fn rejoin_deadline(&self) -> Option<(Instant, String)> {
        let wait = Duration::from_secs_f64(self.cfg().network.rejoin_timeout_s);
        let (name, a) = self.away.iter().min_by_key(|(_, a)| a.since)?;
        Some((
            a.since + wait,
            format!(
                "agent '{name}' was lost during {} ({}) and did not rejoin within {:.0} s",
                a.during,
                a.reason,
                wait.as_secs_f64()
            ),
        ))
    }

    /// Handles an event that is not the one being waited for.
    fn background(&mut self, ev: Event) -> Result<Option<(String, AgentMessage)>> {
        match ev {
            Event::Lost {
                agent,
                link,
                reason,
            } => {
                if self.watchers.get(&agent).is_some_and(|w| w.link == link) {
                    bail!("projector host '{agent}' was lost: {reason}")
                }
                if let Some(i) = self
                    .rejoined
                    .iter()
                    .position(|a| a.name == agent && a.link == link)
                {
                    warn!(%agent, "lost again before it was readmitted: {reason}");
                    self.rejoined.remove(i);
                } else if self.is_current(&agent, link) {
                    self.depart(&agent, reason);
                }
                Ok(None)
            }
            Event::Joined(a) if a.watcher => {
                warn!(host = %a.name, "projector host joined during the capture: refused");
                a.conn
                    .close(close::BUSY.into(), b"the capture is already running");
                Ok(None)
            }
            Event::Joined(a) => {
                if self.agents.contains_key(&a.name) {
                    // Restarted before its old connection timed out.
                    self.depart(&a.name.clone(), "it connected again".into());
                }
                if self.away.contains_key(&a.name) {
                    self.rejoined.retain(|r| r.name != a.name);
                    self.rejoined.push(a);
                } else {
                    a.conn
                        .close(close::BUSY.into(), b"not an agent of this capture");
                }
                Ok(None)
            }
            // From an agent or a projector host, of its current connection.
            Event::Message {
                agent,
                link,
                msg: AgentMessage::LevelReady { level },
            } if self.is_current(&agent, link)
                || self.watchers.get(&agent).is_some_and(|w| w.link == link) =>
            {
                self.plan_arrived(agent, level);
                Ok(None)
            }
            Event::Columns { agent, link, .. } | Event::Message { agent, link, .. }
                if !self.is_current(&agent, link) =>
            {
                debug!(%agent, "dropping a message of a closed connection");
                Ok(None)
            }
            Event::Columns {
                agent,
                header,
                payload,
                link: _,
                bytes,
                decode_s,
            } => {
                let key = (header.camera, header.level, content_kind(header.content));
                let inc = self.incoming.entry(key).or_default();
                if !inc.parts.insert(header.part) {
                    bail!(
                        "agent '{agent}' sent part {} of camera {} level {} twice",
                        header.part,
                        header.camera,
                        header.level
                    );
                }
                if let ColumnContent::Entries { grid } = header.content {
                    if inc.grid.is_some_and(|g| g != grid) {
                        bail!(
                            "agent '{agent}' sent camera {} level {} on two grids",
                            header.camera,
                            header.level
                        );
                    }
                    inc.grid = Some(grid);
                }
                match payload {
                    Payload::Entries(entries) => {
                        self.ingest.blobs += 1;
                        self.ingest.bytes += bytes as u64;
                        self.ingest.entries += entries.len() as u64;
                        self.ingest.decode_s += decode_s;
                        inc.entries.extend(entries);
                    }
                    Payload::State(state) => inc.state = Some(state),
                }
                Ok(None)
            }
            Event::Message {
                agent,
                msg: AgentMessage::Error { message },
                ..
            } => bail!("agent '{agent}' failed: {message}"),
            Event::Message {
                agent,
                msg:
                    AgentMessage::CameraStatus {
                        camera,
                        available,
                        detail,
                    },
                ..
            } => {
                if available {
                    info!(%agent, camera, "camera back: {detail}");
                } else {
                    warn!(%agent, camera, "camera lost: {detail}");
                }
                self.camera_events.push(CameraEvent {
                    agent,
                    camera,
                    available,
                    detail,
                    at_ns: net::now_ns(),
                });
                Ok(None)
            }
            Event::Message { agent, msg, .. } => Ok(Some((agent, msg))),
        }
    }

    /// `agent` (or projector host) has level `level`'s plan.
    fn plan_arrived(&mut self, agent: String, level: u32) {
        if self.plan.as_ref().is_some_and(|p| p.index == level) {
            self.plan_ready.insert(agent);
            if self.plan_everywhere() {
                debug!(
                    level,
                    after_s = self.plan_sent.elapsed().as_secs_f64(),
                    "the level's plan reached every agent"
                );
            }
        }
    }

    /// Sends the current level's plan to the agents still owed it.
    fn send_owed_plan(&mut self) {
        if let Some(plan) = &self.plan {
            for name in self.plan_owed.drain() {
                if let Some(a) = self.agents.get(&name) {
                    let _ = a.tx.send(CoordinatorMessage::Level(plan.clone()));
                }
            }
        }
    }

    /// Whether every agent and projector host has the current level's plan.
    /// With projector hosts connected, a level's first frame waits for it (a
    /// schedule that arrives behind a big plan misses its window: at 16
    /// agents on 2 cores the plan of 121 frames reached the last agent 15 ms
    /// after it was sent, after the first display start, and most agents
    /// missed the level's first two frames). Without, the agents get the plan
    /// behind the first frame (`plan_owed`), and only a plan sent otherwise
    /// (to an agent that rejoined before the first frame) is waited for.
    fn plan_everywhere(&self) -> bool {
        self.agents
            .keys()
            .chain(self.watchers.keys())
            .all(|a| self.plan_ready.contains(a))
    }

    fn schedule(
        &mut self,
        kind: FrameKind,
        pattern: Option<Pattern>,
        exposures_us: &[u32],
        frame_id: Option<(u64, u32)>,
        room: Room,
        to: &[String],
    ) -> InFlight {
        let timing = &self.shared.cfg.timing;
        let busy_ns = timing.busy_ns(exposures_us, self.real_cameras);
        let window_ns = busy_ns + self.slack.current_us().max(room.least_slack_us) * 1000;
        // A retake gets a longer lead: a late schedule is the usual cause of a miss.
        let attempt_lead = timing.schedule_lead_us << room.lead_shift.min(6);
        let lead = net::now_ns() + attempt_lead * 1000;
        let display_start_ns = lead.max(self.last_end_ns);
        self.last_end_ns = display_start_ns + window_ns;
        let (frame_id, attempt) = frame_id.unwrap_or_else(|| {
            self.next_frame_id += 1;
            (self.next_frame_id - 1, 0)
        });
        let schedule = FrameSchedule {
            frame_id,
            attempt,
            kind,
            pattern,
            exposures_us: exposures_us.to_vec(),
            gain: self.cfg().capture.bracket.gain,
            display_start_ns,
            window_ns,
        };
        for name in to {
            let _ = self.agents[name]
                .tx
                .send(CoordinatorMessage::Frame(schedule.clone()));
        }
        // The projector shows every showing, retakes too.
        self.to_projectors(CoordinatorMessage::Frame(schedule.clone()));
        let (level, index) = match kind {
            FrameKind::Level { level, index } => (Some(level), Some(index)),
            _ => (None, None),
        };
        self.frames.push(FrameTiming {
            frame_id,
            attempt,
            kind: match kind {
                FrameKind::Flood => "flood",
                FrameKind::Dark => "dark",
                FrameKind::Level { .. } => "level",
            }
            .into(),
            level,
            index,
            display_start_ns,
            window_ns,
            exposures_us: exposures_us.to_vec(),
            exposures: Vec::new(),
            missed_by: Vec::new(),
            presented_ns: None,
        });
        InFlight {
            schedule,
            waiting: to.iter().cloned().collect(),
            timing: self.frames.len() - 1,
            planned_end_ns: display_start_ns + busy_ns,
            missed: Vec::new(),
            overrun_us: 0,
            teaches_slack: false,
        }
    }

    /// Camera time a bracket needs: its exposures and their readouts.
    fn bracket_s(&self, exposures_us: &[u32]) -> f64 {
        let readout = self.cfg().timing.readout_us * exposures_us.len() as u64;
        (exposures_us.iter().map(|&e| e as u64).sum::<u64>() + readout) as f64 * 1e-6
    }

    /// Shows `frames` in order, at most `pipeline_depth` ahead of the slowest
    /// agent, retaking a frame for an agent that missed its window. The first
    /// `new_patterns` of them show patterns not shown before (the rest repeat
    /// one: the darks after the first). Returns per frame whether some
    /// camera saturated.
    ///
    /// While an agent is lost no new frame is scheduled (the others would
    /// capture it for nothing); one that rejoins is shown every frame of the
    /// current level again, for it alone, before the schedule goes on. With
    /// no frames, this only waits for the lost agents and replays.
    async fn show(
        &mut self,
        frames: Vec<(FrameKind, Option<Pattern>, Vec<u32>)>,
        new_patterns: usize,
    ) -> Result<Vec<bool>> {
        let depth = self.cfg().timing.pipeline_depth as usize;
        let max_retakes = self.cfg().timing.max_retakes;
        let mut flight: VecDeque<InFlight> = VecDeque::new();
        let mut replay: VecDeque<(usize, String)> = VecDeque::new();
        let mut done = vec![false; frames.len()];
        let mut saturated = vec![false; frames.len()];
        let first_id = self.next_frame_id;
        // This call's frame ids are first_id.., replays of them included.
        let ours = |id: u64| {
            id.checked_sub(first_id)
                .map(|k| k as usize)
                .filter(|&k| k < frames.len())
        };
        let mut next = 0;
        let mut finished = 0;
        // A level's frames: the first waits until its plan is everywhere.
        let level_frames = matches!(frames.first(), Some((FrameKind::Level { .. }, ..)));
        // A frame's deadline: generous, the level timeout.
        let patience = Duration::from_secs_f64(self.cfg().network.level_timeout_s);
        loop {
            for name in self.readmit()? {
                replay.extend((0..self.level_log.len()).map(|i| (i, name.clone())));
            }
            while flight.len() < depth {
                if let Some((i, agent)) = replay.pop_front() {
                    let l = self.level_log[i].clone();
                    let attempt = self.next_attempt(l.frame_id);
                    let f = self.schedule(
                        l.kind,
                        l.pattern,
                        &l.exposures_us,
                        Some((l.frame_id, attempt)),
                        Room::default(),
                        &[agent],
                    );
                    self.stats.frames += l.exposures_us.len() as u64;
                    // (A replay, like a retake, teaches the slack nothing.)
                    flight.push_back(f);
                } else if next < frames.len()
                    && self.away.is_empty()
                    && self.rejoined.is_empty()
                    && (next > 0
                        || !level_frames
                        || !self.plan_owed.is_empty()
                        || self.plan_everywhere())
                {
                    let (kind, pattern, exposures) = frames[next].clone();
                    let everyone: Vec<String> = self.agents.keys().cloned().collect();
                    let mut f = self.schedule(
                        kind,
                        pattern.clone(),
                        &exposures,
                        None,
                        Room::default(),
                        &everyone,
                    );
                    self.camera_bound_s += self.bracket_s(&exposures);
                    self.level_log.push(Logged {
                        frame_id: f.schedule.frame_id,
                        kind,
                        pattern,
                        exposures_us: exposures.clone(),
                    });
                    self.stats.frames += exposures.len() as u64;
                    self.stats.patterns += (next < new_patterns) as u64;
                    f.teaches_slack = f.schedule.attempt == 0 && !flight.is_empty();
                    flight.push_back(f);
                    next += 1;
                    // The plan right behind the first frame's schedule: the
                    // agents need it only to process that frame.
                    self.send_owed_plan();
                } else {
                    break;
                }
            }
            if finished == frames.len()
                && flight.is_empty()
                && replay.is_empty()
                && self.away.is_empty()
                && self.rejoined.is_empty()
            {
                break;
            }
            let ev = match self.rejoin_deadline() {
                // Paused: the next event may be the lost agent coming back.
                Some((deadline, error)) if flight.is_empty() => {
                    match tokio::time::timeout_at(deadline.into(), self.events.recv()).await {
                        Ok(Some(e)) => e,
                        Ok(None) => bail!("the server stopped"),
                        Err(_) => bail!("{error}"),
                    }
                }
                _ => {
                    let what = if next == 0
                        && level_frames
                        && self.plan_owed.is_empty()
                        && !self.plan_everywhere()
                    {
                        "the level's plan to reach every agent"
                    } else {
                        "frame reports"
                    };
                    self.next_event(Instant::now() + patience, what).await?
                }
            };
            if let Some((agent, msg)) = self.background(ev)? {
                match msg {
                    AgentMessage::FrameDone(d) => {
                        let Some(pos) = flight.iter().position(|f| {
                            f.schedule.frame_id == d.frame_id
                                && f.schedule.attempt == d.attempt
                                && f.waiting.contains(&agent)
                        }) else {
                            bail!(
                                "agent '{agent}' reported frame {} attempt {}, which is not being shown",
                                d.frame_id,
                                d.attempt
                            );
                        };
                        let timing = flight[pos].timing;
                        for e in &d.cameras {
                            self.frames[timing].exposures.push(ExposureTiming {
                                agent: agent.clone(),
                                camera: e.camera,
                                start_ns: e.start_ns,
                                end_ns: e.end_ns,
                                device_timestamps_ns: e.device_timestamps_ns.clone(),
                            });
                        }
                        // How late this agent's cameras were done (the slack is
                        // chosen from the latest agent's of each showing).
                        let planned = flight[pos].planned_end_ns;
                        let overrun_us = d
                            .cameras
                            .iter()
                            .map(|c| c.end_ns.saturating_sub(planned) / 1000)
                            .max()
                            .unwrap_or(0);
                        flight[pos].overrun_us = flight[pos].overrun_us.max(overrun_us);
                        if d.missed {
                            let before = self.slack.current_us();
                            self.slack.missed(overrun_us);
                            if self.slack.current_us() > before {
                                info!(
                                    slack_us = self.slack.current_us(),
                                    overrun_us, "display windows widened after a miss"
                                );
                            }
                        }
                        flight[pos].waiting.remove(&agent);
                        if d.missed {
                            self.frames[timing].missed_by.push(agent.clone());
                            let n = self.retakes.entry((d.frame_id, agent.clone())).or_default();
                            *n += 1;
                            let n = *n;
                            if n > max_retakes {
                                bail!(
                                    "agent '{agent}' missed the display window of frame {} {} times",
                                    d.frame_id,
                                    n
                                );
                            }
                            warn!(%agent, frame = d.frame_id, "missed its display window: retaking");
                            flight[pos].missed.push((agent.clone(), n));
                        } else if matches!(flight[pos].schedule.kind, FrameKind::Level { .. })
                            && d.cameras.iter().any(|c| c.saturated)
                        {
                            // Brighter than its bracket was planned for: the
                            // cameras that saturated did not use it.
                            let s = flight[pos].schedule.clone();
                            if s.exposures_us.first() <= self.ladder.first() {
                                bail!(
                                    "agent '{agent}' reported frame {} saturated at {} us, the shortest calibrated exposure",
                                    d.frame_id,
                                    s.exposures_us.first().copied().unwrap_or(0)
                                );
                            }
                            let attempt = self.next_attempt(d.frame_id);
                            debug!(%agent, frame = d.frame_id, attempt, "saturated at its planned bracket: taking it again with every exposure");
                            let ladder = self.ladder.clone();
                            let retake = self.schedule(
                                s.kind,
                                s.pattern.clone(),
                                &ladder,
                                Some((s.frame_id, attempt)),
                                Room::default(),
                                std::slice::from_ref(&agent),
                            );
                            self.stats.frames += ladder.len() as u64;
                            self.stats.bracket_retakes += 1;
                            self.camera_bound_s += self.bracket_s(&ladder);
                            flight.push_back(retake);
                        } else if let Some(k) = ours(d.frame_id) {
                            saturated[k] |= d.cameras.iter().any(|c| c.saturated);
                        }
                    }
                    AgentMessage::LevelDone { level, cameras } => {
                        // The others' results, while a rejoined agent catches up.
                        self.note_level_done(agent, level, cameras)?;
                    }
                    other => {
                        bail!("agent '{agent}' sent {other:?} while frames were being shown")
                    }
                }
            }
            // A lost agent owes nothing; a frame is complete once no agent
            // owes a report for any of its showings.
            for f in flight.iter_mut() {
                f.waiting.retain(|a| self.agents.contains_key(a));
                f.missed.retain(|(a, _)| self.agents.contains_key(a));
            }
            while let Some(pos) = flight.iter().position(|f| f.waiting.is_empty()) {
                let f = flight.remove(pos).unwrap();
                let id = f.schedule.frame_id;
                let window_us = f.schedule.window_ns / 1000;
                match f.teaches_slack {
                    true => self.slack.showing(f.overrun_us, window_us),
                    false => self.slack.untaught_showing(window_us),
                }
                if !f.missed.is_empty() {
                    // One showing again for every agent that missed this one;
                    // it stands in for their share of the frame.
                    let attempt = self.next_attempt(id);
                    let misses = f.missed.iter().map(|&(_, n)| n).max().unwrap_or(1);
                    let agents: Vec<String> = f.missed.into_iter().map(|(a, _)| a).collect();
                    debug!(frame = id, attempt, ?agents, "showing a missed frame again");
                    let s = f.schedule;
                    // More lead and slack on every miss of it (see
                    // `retake_slack_us`).
                    let room = Room {
                        lead_shift: misses,
                        least_slack_us: crate::slack::retake_slack_us(f.overrun_us, misses),
                    };
                    let retake = self.schedule(
                        s.kind,
                        s.pattern,
                        &s.exposures_us,
                        Some((id, attempt)),
                        room,
                        &agents,
                    );
                    flight.push_back(retake);
                }
                if let Some(k) = ours(id) {
                    if !done[k] && !flight.iter().any(|f| f.schedule.frame_id == id) {
                        done[k] = true;
                        finished += 1;
                        let (agents, away) = (&self.agents, &self.away);
                        let retakes = &self.retakes;
                        self.progress
                            .frame_done(self.entries_stored, || health(agents, away, retakes));
                    }
                }
            }
        }
        Ok(saturated)
    }

    /// The next showing's attempt number of frame `id`.
    fn next_attempt(&mut self, id: u64) -> u32 {
        let n = self.attempts.entry(id).or_default();
        *n += 1;
        *n
    }

    /// An agent's end-of-level report, checked against the cameras it drives.
    fn note_level_done(
        &mut self,
        agent: String,
        level: u32,
        cameras: Vec<CameraLevel>,
    ) -> Result<()> {
        let own = &self.agents[&agent].cameras;
        let mut got: Vec<u32> = cameras.iter().map(|c| c.camera).collect();
        got.sort_unstable();
        let mut want = own.clone();
        want.sort_unstable();
        if got != want {
            bail!("agent '{agent}' reported cameras {got:?} for level {level}, it drives {want:?}");
        }
        self.level_done.insert(agent, (level, cameras));
        Ok(())
    }

    /// Floodlit bracket (extended downwards until nothing saturates) and dark
    /// brackets, then every camera's calibration.
    async fn calibrate(&mut self) -> Result<Vec<LevelSummary>> {
        self.progress.begin("calibration".into(), 0, 1);
        let bracket = self.cfg().capture.bracket.exposures_us.clone();
        let mut flood = Vec::new();
        let mut brackets = vec![bracket];
        let mut first = true;
        loop {
            let frames = brackets
                .iter()
                .map(|e| (FrameKind::Flood, Some(Pattern::Flood), e.clone()))
                .collect();
            let saturated = self.show(frames, first as usize).await?;
            first = false;
            // Two steps at a time (`shorter_floods`).
            match common::capture::next_floods(&mut flood, &brackets, &saturated) {
                Some(next) => brackets = next,
                None => break,
            }
            debug!(
                shorter = ?brackets,
                "the floodlit frame saturates: showing shorter exposures"
            );
        }
        let repeats = self.cfg().capture.dark_repeats;
        let darks: Vec<_> = (0..repeats)
            .map(|_| (FrameKind::Dark, Some(Pattern::Dark), flood.clone()))
            .collect();
        // Only the first dark bracket is a new pattern. (Shown in one call,
        // the repeats follow it back to back: as two, the second waited for
        // the first's reports, 6-8 ms at 16 agents.)
        self.show(darks, 1).await?;
        let level = self
            .end_level(CALIBRATION_LEVEL, BlockGrid::Quad { level: 0 })
            .await?;
        self.progress.finish_line();
        let mut summaries = Vec::new();
        for c in level {
            let cal = c
                .calibration
                .ok_or_else(|| anyhow!("camera {} sent no calibration figures", c.camera))?;
            self.stats.dark_noise_dn.push(cal.dark_noise_dn);
            self.stats.noise_floor.push(cal.noise_floor);
            summaries.push(c.summary);
        }
        self.store.manifest.capture.dark_noise_dn = self.stats.dark_noise_dn.clone();
        self.store.manifest.capture.noise_floor = self.stats.noise_floor.clone();
        self.record_progress(None, None, false, false)?;
        Ok(summaries)
    }

    /// Records that every camera captured `level`: in the store now, or, while
    /// the level is still being written, with it once it is durable.
    /// `complete`: the capture is complete with this level (its finishing
    /// time is taken now).
    fn record_progress(
        &mut self,
        level: Option<u32>,
        stats: Option<LevelStats>,
        complete: bool,
        last: bool,
    ) -> Result<()> {
        let p = LevelProgress {
            level,
            next_frame_id: self.next_frame_id,
            patterns: self.stats.patterns,
            frames: self.stats.frames,
            stats,
            last,
        };
        if complete {
            self.store.manifest.capture.finished_unix_s = Some(unix_s());
        }
        match &mut self.storing {
            Some(s) => {
                let r = Recorded {
                    progress: p,
                    complete,
                };
                if let Some(tx) = s.to_job.take() {
                    let _ = tx.send((r.clone(), self.store.manifest.capture.clone()));
                    s.sent = Some(r.clone());
                }
                s.progress = Some(r);
            }
            None => {
                self.store.manifest.complete = complete;
                self.store.record_progress(p)?;
            }
        }
        Ok(())
    }

    /// Waits for the level being written (and its manifest): records it in
    /// memory and acknowledges it to the agents.
    fn settle_store(&mut self) -> Result<()> {
        let Some(mut s) = self.storing.take() else {
            return Ok(());
        };
        drop(s.to_job.take());
        let (staged, secs) = tokio::task::block_in_place(|| s.job.join())
            .map_err(|_| anyhow!("the store's writing thread panicked"))?;
        let staged = staged?;
        let t = Instant::now();
        let complete = s.progress.as_ref().is_some_and(|r| r.complete);
        let progress = s.progress.as_ref().map(|r| r.progress.clone());
        if s.progress == s.sent {
            self.store.note_levels(&staged, progress);
            self.store.manifest.complete = complete;
        } else {
            // Progress recorded again after the thread had it: written here.
            self.store.manifest.complete = complete;
            self.store.commit_levels(staged, progress)?;
        }
        self.ingest.store_s += secs + t.elapsed().as_secs_f64();
        for (agent, level, camera) in s.acks {
            if let Some(a) = self.agents.get(&agent) {
                let _ = a.tx.send(CoordinatorMessage::Ack { level, camera });
            }
        }
        Ok(())
    }

    /// Resuming: the last level every camera stored becomes every agent's
    /// pipeline state again; returns the summaries of every stored level, in
    /// order, for the planner to replay.
    fn restore(&mut self) -> Result<Option<Vec<Vec<LevelSummary>>>> {
        let progress = self.store.manifest.progress.clone();
        let last = progress.last().expect("resuming after some level");
        info!(
            levels = progress.len(),
            next_frame = last.next_frame_id,
            "resuming after level {:?}",
            last.level
        );
        self.entries_stored = self
            .store
            .manifest
            .cameras
            .iter()
            .flat_map(|c| &c.levels)
            .map(|l| l.nnz)
            .sum();
        self.next_frame_id = last.next_frame_id;
        self.stats.patterns = last.patterns;
        self.stats.frames = last.frames;
        self.stats.levels = progress.iter().filter_map(|p| p.stats.clone()).collect();
        self.stats.dark_noise_dn = self.store.manifest.capture.dark_noise_dn.clone();
        self.stats.noise_floor = self.store.manifest.capture.noise_floor.clone();
        if last.last {
            // Every level is stored (the last without checkpoints): what
            // is left is the capture's end.
            info!("every level is stored: finishing the capture");
            return Ok(None);
        }
        let mut history = Vec::new();
        for p in &progress {
            let mut summaries = Vec::new();
            for c in 0..self.shared.views.len() {
                summaries.push(
                    self.store
                        .read_checkpoint(self.first_camera + c, p.level)?
                        .0,
                );
            }
            history.push(summaries);
        }
        for a in self.agents.values() {
            self.restore_agent(a)?;
        }
        Ok(Some(history))
    }

    /// Sends an agent its cameras' state after the last stored level (none
    /// before the calibration is stored: it starts afresh).
    fn restore_agent(&self, a: &AgentLink) -> Result<()> {
        let Some(last) = self.store.manifest.progress.last().filter(|p| !p.last) else {
            // (After the last level there is nothing to resume.)
            return Ok(());
        };
        for &c in &a.cameras {
            let camera = self.first_camera + c as usize;
            let (_, state) = self.store.read_checkpoint(camera, last.level)?;
            // A level's state is restored with the calibration's, which alone
            // carries the dark reference.
            let calibration = match last.level {
                Some(_) => self.store.read_checkpoint(camera, None)?.1,
                None => Vec::new(),
            };
            debug!(
                agent = %a.name,
                camera = c,
                bytes = state.len(),
                calibration_bytes = calibration.len(),
                "restoring"
            );
            let _ = a.tx.send(CoordinatorMessage::Restore {
                camera: c,
                level: last.level.unwrap_or(CALIBRATION_LEVEL),
                state,
                calibration,
            });
        }
        Ok(())
    }

    /// Plans and shows levels until the planner is done. `history` holds the
    /// summaries of the calibration and of every level already stored (when
    /// resuming): the planner, being deterministic, replays them.
    async fn levels(&mut self, mut history: Vec<Vec<LevelSummary>>) -> Result<()> {
        let p = self.cfg().projector_size();
        let mut planner = self.cfg().capture.planner(p);
        let brackets = self.bracket_planner(&history[0])?;
        let mut summaries = history.pop().expect("the calibration's summaries");
        for (i, s) in history.iter().enumerate() {
            match planner.next_level(s) {
                Some(plan) if plan.index as usize == i => {}
                other => bail!(
                    "replaying the stored levels: level {i} planned as {:?}",
                    other.map(|p| p.index)
                ),
            }
        }
        // The level just captured, recorded once the next is planned: when
        // there is none, the capture is complete with it (unless renormalised
        // after it).
        let mut captured: Option<(u32, LevelStats)> = None;
        let renormalise = self.cfg().capture.renormalise;
        loop {
            let t = Instant::now();
            let next = planner.next_level(&summaries);
            let planned = t.elapsed();
            if let Some((index, stats)) = captured.take() {
                let complete = next.is_none() && !renormalise;
                self.record_progress(Some(index), Some(stats), complete, next.is_none())?;
            }
            let Some(plan) = next else {
                break;
            };
            info!(
                level = plan.index,
                grid = ?plan.grid,
                frames = plan.frames.len(),
                "level planned"
            );
            self.plan = Some(plan.clone());
            self.plan_ready.clear();
            let lit = plan
                .frames
                .iter()
                .map(|f| match f {
                    Pattern::Blocks { ids, .. } => ids.len(),
                    _ => 0,
                })
                .sum();
            self.progress
                .begin(format!("level {}", plan.index), plan.frames.len(), lit);
            if self.watchers.is_empty() {
                // The agents' copies go behind the level's first frame.
                self.to_projectors(CoordinatorMessage::Level(plan.clone()));
                self.plan_owed = self.agents.keys().cloned().collect();
            } else {
                // A projector host shows the first frame from the plan: it
                // must have it before that window.
                self.broadcast(CoordinatorMessage::Level(plan.clone()));
            }
            self.plan_sent = Instant::now();
            // Planned per frame, or the whole calibrated bracket for every frame.
            let exposures = match &brackets {
                Some(b) => b.plan(&plan, &summaries, p),
                None => vec![self.ladder.clone(); plan.frames.len()],
            };
            debug!(
                level = plan.index,
                blocks_s = planned.as_secs_f64(),
                brackets_s = (t.elapsed() - planned).as_secs_f64(),
                "level and brackets planned"
            );
            let frames: Vec<_> = exposures
                .into_iter()
                .enumerate()
                .map(|(i, e)| {
                    (
                        FrameKind::Level {
                            level: plan.index,
                            index: i as u32,
                        },
                        None,
                        e,
                    )
                })
                .collect();
            let new = frames.len();
            self.show(frames, new).await?;
            let cams = self.end_level(plan.index, plan.grid).await?;
            let nnz = cams.iter().map(|c| c.entries as usize).sum();
            self.entries_stored += nnz as u64;
            self.progress.finish_line();
            summaries = cams.into_iter().map(|c| c.summary).collect();
            let stats = LevelStats::of(&plan, nnz, t.elapsed().as_secs_f64());
            info!(
                level = stats.index,
                frames = stats.frames,
                entries = stats.nnz,
                wall_s = format!("{:.2}", stats.wall_s),
                "level stored"
            );
            self.stats.levels.push(stats.clone());
            captured = Some((plan.index, stats));
        }
        Ok(())
    }

    /// The bracket planner, from the calibration's summaries (`None`: every
    /// level frame takes the whole calibrated bracket, `self.ladder`).
    fn bracket_planner(&mut self, calibration: &[LevelSummary]) -> Result<Option<BracketPlanner>> {
        let capture = &self.shared.cfg.capture;
        self.ladder = calibration
            .first()
            .map(|s| s.ceilings.iter().map(|c| c.0).collect())
            .unwrap_or_default();
        if self.ladder.is_empty() {
            // A store written before brackets were planned.
            self.ladder = capture.bracket.exposures_us.clone();
            if capture.plan_brackets {
                warn!(
                    "the calibration has no exposure ceilings: every frame takes the whole bracket"
                );
            }
            return Ok(None);
        }
        let planner = BracketPlanner::from_calibration(calibration, capture.bracket_margin)
            .map_err(|e| anyhow!("planning brackets: {e}"))?;
        Ok(capture.plan_brackets.then_some(planner))
    }

    /// Ends a level on every agent, collects summaries and columns, stores
    /// them durably and acknowledges. Returns the cameras' reports by rig index.
    async fn end_level(&mut self, level: u32, grid: BlockGrid) -> Result<Vec<CameraLevel>> {
        // (A level whose first frame was never scheduled still owes its plan.)
        self.send_owed_plan();
        self.to_projectors(CoordinatorMessage::EndLevel { level });
        let started = Instant::now();
        let timeout = Duration::from_secs_f64(self.cfg().network.level_timeout_s);
        let mut deadline = Instant::now() + timeout;
        // The capture's last level, as planned: no level is captured after
        // it, so the agents send no pipeline state to resume from (nor is one
        // stored; `restore`).
        let last = self.plan.as_ref().is_some_and(|p| p.last);
        loop {
            if !self.away.is_empty() || !self.rejoined.is_empty() {
                // Wait for the lost agents and show them the level again.
                self.show(Vec::new(), 0).await?;
                deadline = Instant::now() + timeout;
            }
            for (name, a) in &self.agents {
                // An agent ends a level by itself once every camera of it
                // has used every frame: one whose results are in has no
                // use for the message (at 16 agents most of them, each a
                // wake-up of its three threads just as the level ends).
                let done = self.level_done.get(name).is_some_and(|(l, _)| *l == level);
                if !done && self.end_sent.insert(name.clone()) {
                    debug!(agent = %name, level, "level's end sent (its results are not in)");
                    let _ = a.tx.send(CoordinatorMessage::EndLevel { level });
                }
            }
            let complete = self.agents.keys().all(|a| {
                self.level_done.get(a).is_some_and(|(l, cams)| {
                    *l == level
                        && cams.iter().all(|c| {
                            let got = |kind| {
                                self.incoming
                                    .get(&(c.camera, level, kind))
                                    .map_or(0, |i| i.parts.len() as u32)
                            };
                            got(ENTRIES) == c.parts
                                && (last || got(STATE) == 1)
                                && (c.calibration.is_none() || got(FLOOD) == 1)
                        })
                })
            });
            // (Lost and returning agents were waited for at the top.)
            if complete {
                break;
            }
            let waiting: Vec<String> = self
                .agents
                .keys()
                .filter(|a| !self.level_done.contains_key(*a))
                .cloned()
                .collect();
            let ev = self
                .next_event(
                    deadline,
                    &format!("level {level} results (from {waiting:?})"),
                )
                .await?;
            if let Some((agent, msg)) = self.background(ev)? {
                match msg {
                    AgentMessage::LevelDone { level: l, cameras } if l == level => {
                        self.note_level_done(agent, l, cameras)?;
                    }
                    other => bail!("agent '{agent}' sent {other:?} at the end of level {level}"),
                }
            }
        }
        let waited = started.elapsed();
        self.end_sent.clear();
        self.level_log.clear();
        // (Nothing runs after the last level that its write could disturb,
        // and the capture's end waits for it.)
        self.plan = None;
        // Store every camera's level, then acknowledge it.
        let mut reports: Vec<(String, CameraLevel)> = self
            .level_done
            .drain()
            .flat_map(|(a, (_, cams))| cams.into_iter().map(move |c| (a.clone(), c)))
            .collect();
        reports.sort_by_key(|(_, c)| c.camera);
        // Each camera's level as it came in (checked here, so that a bad
        // report stops the capture now): the floodlit image, the entries and
        // the pipeline's state.
        let mut levels = Vec::with_capacity(reports.len());
        for (agent, c) in &reports {
            let flood = self.incoming.remove(&(c.camera, level, FLOOD)).map(|inc| {
                let mut flood: Vec<Rgb> = vec![[0.0; 3]; inc.entries.len()];
                for e in &inc.entries {
                    if let Some(v) = flood.get_mut(e.pixel as usize) {
                        *v = e.rgb;
                    }
                }
                flood
            });
            let inc = self
                .incoming
                .remove(&(c.camera, level, ENTRIES))
                .unwrap_or_default();
            if inc.entries.len() as u64 != c.entries {
                bail!(
                    "agent '{agent}' reported {} entries for camera {} level {level}, sent {}",
                    c.entries,
                    c.camera,
                    inc.entries.len()
                );
            }
            let entries = LevelEntries {
                grid: inc.grid.unwrap_or(grid),
                entries: inc.entries,
            };
            let state = self.incoming.remove(&(c.camera, level, STATE));
            let state = (!last).then(|| state.and_then(|i| i.state).expect("checked above"));
            let camera = self.first_camera + c.camera as usize;
            levels.push((camera, entries, c.summary.clone(), state, flood));
        }
        debug!(level, results_s = waited.as_secs_f64(), "level results in");
        // Every camera's level in one durable write, then the manifest
        // naming it, on a thread of its own while the next level is planned
        // and captured (the matrices, the files' encoding and the manifest's
        // fsync too: 5-20 ms a transition at 16 agents, which were on this
        // side of the next level's first frame until 2026-12-20); recorded
        // and acknowledged once durable (the level before, first).
        self.settle_store()?;
        let mut stager = self.store.stager();
        let (to_job, from_session) = std::sync::mpsc::channel::<(Recorded, CaptureInfo)>();
        let job = std::thread::Builder::new()
            .name("store".into())
            .spawn(move || {
                if !last {
                    background_priority();
                }
                let t = Instant::now();
                let levels: Vec<_> = levels
                    .into_iter()
                    .map(|(camera, entries, summary, state, flood)| {
                        let m = LevelMatrix::from_entries(entries);
                        (camera, m, summary, state, flood)
                    })
                    .collect();
                let writes: Vec<LevelWrite> = levels
                    .iter()
                    .map(|(camera, m, summary, state, flood)| LevelWrite {
                        camera: *camera,
                        level,
                        matrix: m,
                        checkpoint: state.as_deref().map(|state| (summary, state)),
                        flood: flood.as_deref(),
                    })
                    .collect();
                let staged = stager.stage_levels(&writes).and_then(|staged| {
                    debug!(
                        level,
                        encode_s = t.elapsed().as_secs_f64(),
                        bytes = staged.bytes(),
                        "level staged, writing"
                    );
                    staged.write().map(|()| staged)
                });
                // The manifest, once the session has recorded the level's
                // progress (at once, as a rule: it does so on the level's
                // return), off the path to the next level's first frame.
                let staged = staged.and_then(|staged| {
                    let (recorded, capture) = from_session.recv().ok().unzip();
                    let complete = recorded.as_ref().is_some_and(|r| r.complete);
                    stager
                        .commit_levels(&staged, recorded.map(|r| r.progress), capture, complete)
                        .map(|()| staged)
                });
                (staged, t.elapsed().as_secs_f64())
            })
            .context("starting the store's writing thread")?;
        self.storing = Some(Storing {
            job,
            to_job: Some(to_job),
            progress: None,
            sent: None,
            acks: reports
                .iter()
                .map(|(agent, c)| (agent.clone(), level, c.camera))
                .collect(),
        });
        Ok(reports.into_iter().map(|(_, c)| c).collect())
    }

    /// Section 3.4's energy renormalisation, applied to the stored levels.
    fn renormalise(&mut self) -> Result<()> {
        let mut t = self.store.read_transport()?;
        // Only this capture's cameras (an appended capture leaves the others).
        for (i, cam) in t.cameras.iter_mut().enumerate().skip(self.first_camera) {
            let flood = self.store.read_flood(i)?.ok_or_else(|| {
                anyhow!("camera {i} has no floodlit image to renormalise against")
            })?;
            cam.renormalise(&flood);
        }
        let stored: Vec<Vec<Option<u32>>> = self
            .store
            .manifest
            .cameras
            .iter()
            .map(|c| {
                c.levels
                    .iter()
                    .filter(|l| l.nnz > 0)
                    .map(|l| l.level)
                    .collect()
            })
            .collect();
        for (i, (cam, ids)) in t
            .cameras
            .iter()
            .zip(stored)
            .enumerate()
            .skip(self.first_camera)
        {
            for (m, id) in cam.levels.iter().zip(ids) {
                self.store.replace_values(i, id, m)?;
            }
        }
        Ok(())
    }
}

/// Makes the calling thread run only on CPU nothing else wants (Linux
/// `SCHED_IDLE`; the threads it starts inherit it; nice 10 where that is
/// refused): the store's writing thread, which encodes, writes and syncs a
/// level while the next one is planned and captured. At a level's
/// transition the agents finishing their levels and the planning of the next
/// are what the cameras wait for; at normal priority the writing took a
/// sixth of this host's CPU there (two cores, 16 agents), at nice 10 still
/// 55 of the 442 ms of CPU the bench's transitions took (perf, 2026-12-24):
/// the file system's work in the write calls, which a nice value only
/// weighs. Nothing waits for it before the next level's end, and the
/// capture's end, where nothing else runs; a level's frames leave the cores
/// idle more than half the time at 16 agents.
#[cfg(target_os = "linux")]
fn background_priority() {
    let param = libc::sched_param { sched_priority: 0 };
    // SAFETY: plain system calls on the calling thread (`pid`/`who` 0: on
    // Linux the policy and the nice value are per thread); `param` outlives
    // the call.
    if unsafe { libc::sched_setscheduler(0, libc::SCHED_IDLE, &param) } == 0 {
        return;
    }
    let idle = std::io::Error::last_os_error();
    let r = unsafe { libc::setpriority(libc::PRIO_PROCESS, 0, 10) };
    if r != 0 {
        debug!(
            "the store's thread keeps its priority: SCHED_IDLE: {idle}; nice 10: {}",
            std::io::Error::last_os_error()
        );
    }
}

#[cfg(not(target_os = "linux"))]
fn background_priority() {}
