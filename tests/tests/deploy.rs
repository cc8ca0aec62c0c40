//! The systemd units in `configs/systemd/`: `systemd-analyze verify` accepts
//! them (with the binaries where this build put them), and the node agent's
//! unit command line, run as the unit would run it, serves a capture.

use e2e::{bin, real_time_rig, wait, Rig};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::Duration;

fn units() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/systemd")
}

/// The unit's text with the installed paths replaced by this build's.
fn localised(name: &str, config: &Path) -> String {
    let text = std::fs::read_to_string(units().join(name)).unwrap();
    let dir = bin("coordinator").parent().unwrap().to_path_buf();
    text.replace("/usr/local/bin/", &format!("{}/", dir.display()))
        .replace(
            "/etc/dual-photography/agent.toml",
            &config.display().to_string(),
        )
}

/// `KEY=` lines of the [Service] section.
fn service_values(unit: &str, key: &str) -> Vec<String> {
    unit.lines()
        .filter_map(|l| l.strip_prefix(&format!("{key}=")))
        .map(str::to_string)
        .collect()
}

#[test]
fn the_units_verify_and_the_agent_unit_command_serves_a_capture() {
    let rig = Rig::new("deploy", real_time_rig(1));
    let p = common::net::RigPki::new(&rig.pki);
    let agent_cfg = rig.agent_config(
        "agent-0",
        &p.agent_cert("agent-0"),
        &p.agent_key("agent-0"),
        &p.ca_cert(),
    );

    if Command::new("systemd-analyze")
        .arg("--version")
        .output()
        .is_ok()
    {
        let dir = rig.dir.path().join("units");
        std::fs::create_dir_all(&dir).unwrap();
        let mut files = Vec::new();
        for (name, as_name) in [
            ("node-agent.service", "node-agent.service"),
            (
                "coordinator-capture@.service",
                "coordinator-capture@scene1.service",
            ),
            (
                "coordinator-serve@.service",
                "coordinator-serve@scene1.service",
            ),
        ] {
            let f = dir.join(as_name);
            std::fs::write(&f, localised(name, &agent_cfg)).unwrap();
            files.push(f);
        }
        let out = Command::new("systemd-analyze")
            .args(["verify", "--man=no"])
            .args(&files)
            .output()
            .unwrap();
        let msg = String::from_utf8_lossy(&out.stderr);
        assert!(out.status.success(), "systemd-analyze verify: {msg}");
        println!(
            "systemd-analyze verify: {}",
            if msg.trim().is_empty() {
                "clean"
            } else {
                msg.trim()
            }
        );
    } else {
        eprintln!("systemd-analyze is not installed: unit syntax not verified");
    }

    // The agent unit's ExecStart and Environment, as systemd would run them.
    let unit = localised("node-agent.service", &agent_cfg);
    let exec = service_values(&unit, "ExecStart");
    assert_eq!(exec.len(), 1, "{unit}");
    let argv: Vec<&str> = exec[0].split_whitespace().collect();
    assert!(
        !argv.contains(&"--once"),
        "a deployed agent serves capture after capture"
    );
    assert_eq!(service_values(&unit, "Restart"), ["always"]);
    let mut coordinator = rig.start_coordinator();
    let mut cmd = Command::new(argv[0]);
    cmd.args(&argv[1..])
        .stdout(Stdio::null())
        .stderr(Stdio::null());
    for e in service_values(&unit, "Environment") {
        let (k, v) = e.split_once('=').unwrap();
        cmd.env(k, v);
    }
    let mut agent = cmd.spawn().unwrap();
    let s = wait(&mut coordinator, Duration::from_secs(120));
    // Still serving: it waits for the next capture.
    let alive = agent.try_wait().unwrap().is_none();
    let _ = agent.kill();
    let _ = agent.wait();
    assert!(s.is_some_and(|s| s.success()), "{}", rig.log("coordinator"));
    assert!(alive, "the agent exited after the capture");
    assert!(
        common::store::Store::open(&rig.store())
            .unwrap()
            .manifest
            .complete
    );
}
