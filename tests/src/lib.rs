//! Helpers for the end-to-end tests: the built binaries, throwaway rigs (a CA,
//! a rig config, agent configs) and the processes of a capture.
//!
//! The tests start the real `coordinator` and `node-agent` binaries, which
//! `cargo test --workspace` builds before running any test.

pub mod netns;

use common::capture::{capture_in_process, CaptureSettings};
use common::config::{AgentConfig, RigConfig};
use common::sim::{SceneKind, SimCamera, SimScene};
use common::store::Store;
use common::transport::Transport;
use std::collections::{HashMap, HashSet};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::Arc;
use std::time::{Duration, Instant};

/// A binary of this workspace, from the same profile as the running test.
pub fn bin(name: &str) -> PathBuf {
    let exe = std::env::current_exe().expect("test executable path");
    let dir = exe.parent().and_then(|d| d.parent()).expect("target dir");
    let p = dir.join(name);
    assert!(
        p.is_file(),
        "{} is missing: run the tests with `cargo test --release --workspace`, which builds it",
        p.display()
    );
    p
}

/// A directory removed when the test passes (kept for a look when it fails).
pub struct TempDir(pub PathBuf);

impl TempDir {
    pub fn new(name: &str) -> TempDir {
        let d = std::env::temp_dir().join(format!("dp-e2e-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        TempDir(d)
    }
    pub fn path(&self) -> &Path {
        &self.0
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        if !std::thread::panicking() {
            let _ = std::fs::remove_dir_all(&self.0);
        }
    }
}

/// A Python with numpy and scipy: `$DP_PYTHON`, or a venv the tests make once
/// in `target/py-venv` (pip from PyPI).
pub fn python() -> PathBuf {
    python_with(&[("numpy", "numpy"), ("scipy", "scipy")])
}

/// The tests' Python venv with these `(module, pip requirement)` importable.
pub fn python_with(modules: &[(&str, &str)]) -> PathBuf {
    let imports = modules.iter().map(|m| m.0).collect::<Vec<_>>().join(", ");
    let ok = |py: &Path| {
        Command::new(py)
            .args(["-c", &format!("import {imports}")])
            .status()
            .is_ok_and(|s| s.success())
    };
    if let Some(p) = std::env::var_os("DP_PYTHON") {
        let p = PathBuf::from(p);
        if ok(&p) {
            return p;
        }
    }
    let py = venv().join("bin").join("python");
    if !ok(&py) {
        if !py.exists() {
            run_ok(Command::new("python3").args(["-m", "venv"]).arg(venv()));
        }
        run_ok(
            Command::new(&py)
                .args(["-m", "pip", "install", "-q"])
                .args(modules.iter().map(|m| m.1)),
        );
    }
    assert!(ok(&py), "{} cannot import {imports}", py.display());
    py
}

/// The tests' Python venv (`target/py-venv`).
pub fn venv() -> PathBuf {
    let exe = std::env::current_exe().unwrap();
    exe.ancestors().nth(3).expect("target dir").join("py-venv")
}

/// A UDP port free on loopback right now.
pub fn free_port() -> u16 {
    std::net::UdpSocket::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// Runs a command to completion, panicking with its output if it fails.
pub fn run_ok(cmd: &mut Command) -> String {
    let out = cmd.output().expect("spawn");
    assert!(
        out.status.success(),
        "{cmd:?} failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stderr).into_owned()
}

/// `coordinator rig issue-agent NAME --pki PKI`: a certificate of the rig CA.
pub fn issue_cert(pki: &Path, name: &str) {
    run_ok(
        Command::new(bin("coordinator"))
            .args(["rig", "issue-agent", name, "--pki"])
            .arg(pki),
    );
}

/// One frame showing of `timing.json` (docs/report.md).
pub struct Showing {
    pub frame_id: u64,
    pub attempt: u64,
    /// The display window, coordinator clock.
    pub start_ns: u64,
    pub end_ns: u64,
    pub exposures_us: Vec<u64>,
    /// The exposures that were used: those of agents that did not miss it.
    pub used: Vec<UsedExposure>,
}

pub struct UsedExposure {
    pub agent: String,
    pub start_ns: u64,
    pub end_ns: u64,
    /// How many device timestamps came with it.
    pub device_timestamps: usize,
}

impl Showing {
    /// For an assertion's message: which showing, when (seconds from
    /// `origin_ns`) and for whom.
    pub fn describe(&self, origin_ns: u64) -> String {
        format!(
            "frame {} attempt {} at {:+.3} s, used by {:?}",
            self.frame_id,
            self.attempt,
            (self.start_ns as f64 - origin_ns as f64) * 1e-9,
            self.used
                .iter()
                .map(|u| u.agent.as_str())
                .collect::<Vec<_>>()
        )
    }
}

/// The showings that start after `from_ns` and before `until_ns`, a pause
/// for every agent but `agent`; and those of them that break the pause: a
/// new frame (attempt 0), a frame not shown by `from_ns`, or one another
/// agent used. What a pause allows is a retake, for `agent` alone, of a frame
/// it missed the window of before: that frame is complete (and its retake
/// scheduled) only once the lost agent is declared lost.
pub fn shown_in_pause<'a>(
    showings: &'a [Showing],
    from_ns: u64,
    until_ns: u64,
    agent: &str,
) -> (Vec<&'a Showing>, Vec<&'a Showing>) {
    let before: HashSet<u64> = showings
        .iter()
        .filter(|f| f.start_ns <= from_ns)
        .map(|f| f.frame_id)
        .collect();
    let during: Vec<&Showing> = showings
        .iter()
        .filter(|f| f.start_ns > from_ns && f.start_ns < until_ns)
        .collect();
    let breaches = during
        .iter()
        .copied()
        .filter(|f| {
            f.attempt == 0
                || !before.contains(&f.frame_id)
                || f.used.iter().any(|u| u.agent != agent)
        })
        .collect();
    (during, breaches)
}

/// The showings of a `timing.json`.
pub fn read_timing(path: &Path) -> Vec<Showing> {
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
    let u = |v: &serde_json::Value| v.as_u64().unwrap();
    v.as_array()
        .unwrap()
        .iter()
        .map(|f| {
            let missed = f["missed_by"].as_array().unwrap();
            let start_ns = u(&f["display_start_ns"]);
            Showing {
                frame_id: u(&f["frame_id"]),
                attempt: u(&f["attempt"]),
                start_ns,
                end_ns: start_ns + u(&f["window_ns"]),
                exposures_us: f["exposures_us"]
                    .as_array()
                    .unwrap()
                    .iter()
                    .map(u)
                    .collect(),
                used: f["exposures"]
                    .as_array()
                    .unwrap()
                    .iter()
                    .filter(|x| !missed.contains(&x["agent"]))
                    .map(|x| UsedExposure {
                        agent: x["agent"].as_str().unwrap().to_string(),
                        start_ns: u(&x["start_ns"]),
                        end_ns: u(&x["end_ns"]),
                        device_timestamps: x["device_timestamps_ns"].as_array().unwrap().len(),
                    })
                    .collect(),
            }
        })
        .collect()
}

/// A throwaway rig on loopback: its PKI, config and agent configs.
pub struct Rig {
    pub dir: TempDir,
    pub cfg: RigConfig,
    pub config_path: PathBuf,
    pub pki: PathBuf,
    /// The address agents dial.
    pub addr: String,
    /// The network namespace each process runs in ("coordinator", agent
    /// names), when the test gives them hosts of their own.
    pub netns: HashMap<String, String>,
    /// Per agent, another address to dial (a relay in front of the coordinator).
    pub dial: HashMap<String, String>,
}

impl Rig {
    /// A simulated rig from `cfg`, one agent per camera unless `cfg` lists agents.
    pub fn new(name: &str, cfg: RigConfig) -> Rig {
        Rig::new_at(name, cfg, &format!("127.0.0.1:{}", free_port()))
    }

    /// A rig whose coordinator listens on `listen`.
    pub fn new_at(name: &str, mut cfg: RigConfig, listen: &str) -> Rig {
        let dir = TempDir::new(name);
        let pki = dir.path().join("pki");
        run_ok(
            Command::new(bin("coordinator"))
                .args(["rig", "init"])
                .arg(&pki),
        );
        if cfg.agents.is_empty() {
            cfg.one_agent_per_camera();
        }
        for a in &cfg.agents {
            issue_cert(&pki, &a.name);
        }
        let addr = listen.to_string();
        cfg.network.listen = addr.clone();
        cfg.network.pki = pki.clone();
        let config_path = dir.path().join("rig.toml");
        std::fs::write(&config_path, cfg.to_toml()).unwrap();
        Rig {
            dir,
            cfg,
            config_path,
            pki,
            addr,
            netns: HashMap::new(),
            dial: HashMap::new(),
        }
    }

    /// `program`, in the namespace of process `who` if it has one.
    fn command(&self, who: &str, program: &Path) -> Command {
        match self.netns.get(who) {
            Some(ns) => {
                let mut c = Command::new("ip");
                c.args(["netns", "exec", ns]).arg(program);
                c
            }
            None => Command::new(program),
        }
    }

    pub fn store(&self) -> PathBuf {
        self.dir.path().join("store")
    }
    pub fn timing(&self) -> PathBuf {
        self.dir.path().join("timing.json")
    }

    /// Starts `coordinator capture`; its stderr goes to `coordinator.log`.
    pub fn start_coordinator(&self) -> Child {
        self.coordinator(false)
    }

    /// Starts `coordinator capture --resume STORE`; stderr appended to `coordinator.log`.
    pub fn resume_coordinator(&self) -> Child {
        self.coordinator(true)
    }

    fn coordinator(&self, resume: bool) -> Child {
        let log = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(self.dir.path().join("coordinator.log"))
            .unwrap();
        let mut cmd = self.command("coordinator", &bin("coordinator"));
        cmd.arg("capture");
        if resume {
            cmd.arg("--resume").arg(self.store());
        } else {
            cmd.arg("--config")
                .arg(&self.config_path)
                .arg("--store")
                .arg(self.store());
        }
        cmd.arg("--timing")
            .arg(self.timing())
            .stdout(Stdio::null())
            .stderr(log)
            .spawn()
            .expect("start coordinator")
    }

    /// Writes the config of agent `name` with the given certificate files.
    pub fn agent_config(&self, name: &str, cert: &Path, key: &Path, ca: &Path) -> PathBuf {
        let cameras = self
            .cfg
            .agents
            .iter()
            .find(|a| a.name == name)
            .map(|a| a.cameras.clone())
            .unwrap_or_else(|| vec![self.cfg.cameras[0].name.clone()]);
        let a = AgentConfig {
            name: name.into(),
            coordinator: self.dial.get(name).unwrap_or(&self.addr).clone(),
            server_name: common::net::COORDINATOR_NAME.into(),
            ca: ca.to_path_buf(),
            cert: cert.to_path_buf(),
            key: key.to_path_buf(),
            cameras: self.cfg.sim_agent_cameras(&cameras),
            max_backoff_s: 0.5,
        };
        let path = self.dir.path().join(format!("{name}.toml"));
        std::fs::write(&path, a.to_toml()).unwrap();
        path
    }

    /// Starts a node agent of this rig with its own certificate.
    pub fn start_agent(&self, name: &str) -> Child {
        let p = common::net::RigPki::new(&self.pki);
        let cfg = self.agent_config(name, &p.agent_cert(name), &p.agent_key(name), &p.ca_cert());
        self.spawn_agent(name, &cfg)
    }

    pub fn spawn_agent(&self, name: &str, config: &Path) -> Child {
        self.spawn_agent_with(name, config, true)
    }

    /// Starts a node agent that serves capture after capture (reconnecting when
    /// the coordinator goes away), as a deployed agent does.
    pub fn start_persistent_agent(&self, name: &str) -> Child {
        let p = common::net::RigPki::new(&self.pki);
        let cfg = self.agent_config(name, &p.agent_cert(name), &p.agent_key(name), &p.ca_cert());
        self.spawn_agent_with(name, &cfg, false)
    }

    fn spawn_agent_with(&self, name: &str, config: &Path, once: bool) -> Child {
        let log = std::fs::File::create(self.dir.path().join(format!("{name}.log"))).unwrap();
        let mut cmd = self.command(name, &bin("node-agent"));
        cmd.arg("run");
        if once {
            cmd.arg("--once");
        }
        cmd.arg("--config")
            .arg(config)
            .stdout(Stdio::null())
            .stderr(log)
            .spawn()
            .expect("start node-agent")
    }

    pub fn log(&self, name: &str) -> String {
        std::fs::read_to_string(self.dir.path().join(format!("{name}.log"))).unwrap_or_default()
    }
}

/// Sends `sig` (`-STOP`, `-CONT`, ...) to the processes `pids`.
pub fn signal(sig: &str, pids: &[u32]) {
    let s = Command::new("kill")
        .arg(sig)
        .args(pids.iter().map(u32::to_string))
        .status()
        .unwrap();
    assert!(s.success(), "kill {sig} {pids:?}");
}

/// Waits for a process, killing it after `timeout`.
pub fn wait(child: &mut Child, timeout: Duration) -> Option<std::process::ExitStatus> {
    let t = Instant::now();
    while t.elapsed() < timeout {
        if let Some(s) = child.try_wait().unwrap() {
            return Some(s);
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    let _ = child.kill();
    let _ = child.wait();
    None
}

/// A small simulated rig: `cameras` cameras of `cam` pixels, projector `proj`.
pub fn small_rig(cameras: usize, proj: (u32, u32), cam: (u32, u32)) -> RigConfig {
    let mut cfg = RigConfig::demo();
    cfg.projector.width = proj.0;
    cfg.projector.height = proj.1;
    cfg.set_cameras(cameras, cam.0, cam.1);
    cfg
}

/// A rig whose simulated cameras take their exposure time for real: a short
/// bracket with a sensor 20x as sensitive sees what the demo bracket sees.
pub fn real_time_rig(cameras: usize) -> RigConfig {
    let mut cfg = small_rig(cameras, (64, 48), (48, 36));
    cfg.scene.kind = SceneKind::Plane;
    cfg.capture.bracket.exposures_us = vec![50, 200, 800, 3200];
    cfg.sensor.sensitivity *= 20.0;
    cfg.timing.simulate_exposure_time = true;
    cfg.timing.readout_us = 100;
    cfg
}

pub fn in_process(cfg: &RigConfig, scene: &Arc<SimScene>) -> Transport {
    let mut cams: Vec<SimCamera> = (0..cfg.views().len())
        .map(|i| SimCamera::for_rig(scene.clone(), i, i, cfg.sensor.clone(), cfg.scene.seed))
        .collect();
    let settings: &CaptureSettings = &cfg.capture;
    capture_in_process(&mut cams, settings, &mut |_| {}).transport
}

/// The same entries at every level of every camera, values equal up to the
/// agents' rounding: to f16 and then 7 mantissa bits (`value_bits`: relative
/// 2^-11 + 2^-8) and to
/// a tenth of the noise floor (`quantise_sigmas` 0.5 of `noise_sigmas` 5, the
/// defaults), so a value is off by at most a twentieth of the floor besides.
/// Every stored entry is above the floor, so the smallest stored peak bounds
/// the floor from above.
pub fn assert_same_transport(t: &Transport, reference: &Transport) {
    assert_eq!(t.cameras.len(), reference.cameras.len());
    for (c, (a, b)) in t.cameras.iter().zip(&reference.cameras).enumerate() {
        let smallest = b
            .levels
            .iter()
            .flat_map(|l| l.values.iter())
            .map(|v| v[0].max(v[1]).max(v[2]))
            .fold(f32::INFINITY, f32::min);
        let rounding = 0.05 * smallest.min(1e30) * 1.01;
        assert_eq!(a.levels.len(), b.levels.len(), "camera {c}");
        for (la, lb) in a.levels.iter().zip(&b.levels) {
            assert_eq!(la.grid, lb.grid);
            assert_eq!(la.blocks, lb.blocks, "camera {c} {:?}", la.grid);
            assert_eq!(la.pixels, lb.pixels, "camera {c} {:?}", la.grid);
            for (va, vb) in la.values.iter().zip(&lb.values) {
                for k in 0..3 {
                    let tol =
                        (2f32.powi(-8) + 2f32.powi(-11)) * 1.01 * vb[k].abs() + rounding + 1e-9;
                    assert!((va[k] - vb[k]).abs() <= tol, "{va:?} vs {vb:?}");
                }
            }
        }
    }
}

/// Waits until every stored camera has `levels` levels (calibration included),
/// then a little more, so that the next level is part-way shown.
/// Runs a whole capture on `rig` with agents `agent-0..agents`: the
/// coordinator and every agent must exit successfully within 180 s.
pub fn run_capture(rig: &Rig, agents: usize) {
    finish_capture(rig, rig.start_coordinator(), agents);
}

/// `coordinator capture --resume` with `agents` agents, to its end.
pub fn run_resumed_capture(rig: &Rig, agents: usize) {
    finish_capture(rig, rig.resume_coordinator(), agents);
}

fn finish_capture(rig: &Rig, mut coordinator: Child, agents: usize) {
    let mut children: Vec<_> = (0..agents)
        .map(|i| rig.start_agent(&format!("agent-{i}")))
        .collect();
    let status = wait(&mut coordinator, Duration::from_secs(180));
    assert!(
        status.is_some_and(|s| s.success()),
        "coordinator failed: {}",
        rig.log("coordinator")
    );
    for (i, a) in children.iter_mut().enumerate() {
        let s = wait(a, Duration::from_secs(10));
        assert!(
            s.is_some_and(|s| s.success()),
            "agent-{i}: {}",
            rig.log(&format!("agent-{i}"))
        );
    }
}

pub fn wait_for_levels(rig: &Rig, coordinator: &mut Child, levels: usize, extra: Duration) {
    let t = Instant::now();
    loop {
        assert!(
            t.elapsed() < Duration::from_secs(60),
            "{}",
            rig.log("coordinator")
        );
        assert!(
            coordinator.try_wait().unwrap().is_none(),
            "{}",
            rig.log("coordinator")
        );
        if let Ok(s) = Store::open(&rig.store()) {
            if s.manifest.cameras.iter().all(|c| c.levels.len() >= levels) {
                break;
            }
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    std::thread::sleep(extra);
}

/// The rig's store is complete and its T equals the in-process capture of the
/// same seed (the undisturbed capture), entry for entry.
pub fn assert_stored_t_is_undisturbed(rig: &Rig) {
    let store = Store::open(&rig.store()).unwrap();
    assert!(store.manifest.complete);
    let t = store.read_transport().unwrap();
    let scene = Arc::new(SimScene::build(rig.cfg.scene_params()).unwrap());
    assert_same_transport(&t, &in_process(&rig.cfg, &scene));
}
