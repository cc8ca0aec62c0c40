//! The `node-agent` binary as an operator meets it: config errors name the file,
//! the key and the problem; a key file others can read is refused. (Its being
//! an integration test also makes `cargo test --workspace` build the binary that
//! the end-to-end tests start.)

use std::process::Command;

fn agent(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_node-agent"))
        .args(args)
        .output()
        .expect("run node-agent")
}

#[test]
fn a_bad_config_is_named_with_its_key() {
    let dir = std::env::temp_dir().join(format!("agent-cli-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let cfg = dir.join("agent.toml");
    std::fs::write(
        &cfg,
        "name = \"camhost-0\"\ncoordinator = \"10.0.0.1\"\nca = \"ca.pem\"\ncert = \"c.pem\"\nkey = \"c.key\"\n\
         [[cameras]]\nname = \"cam0\"\ndriver = \"sim\"\nwidth = 8\nheight = 8\n",
    )
    .unwrap();
    let o = agent(&["run", "--once", "--config", cfg.to_str().unwrap()]);
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("agent.toml: coordinator: '10.0.0.1'") && err.contains("IP:port"),
        "{err}"
    );
    // A valid config whose key file is readable by others.
    std::fs::write(
        &cfg,
        std::fs::read_to_string(&cfg)
            .unwrap()
            .replace("10.0.0.1", "127.0.0.1:9"),
    )
    .unwrap();
    let pki = common_pki(&dir);
    let text = std::fs::read_to_string(&cfg)
        .unwrap()
        .replace("ca.pem", &pki.0)
        .replace("c.pem", &pki.1)
        .replace("c.key", &pki.2);
    std::fs::write(&cfg, text).unwrap();
    use std::os::unix::fs::PermissionsExt;
    std::fs::set_permissions(&pki.2, std::fs::Permissions::from_mode(0o644)).unwrap();
    let o = agent(&["run", "--once", "--config", cfg.to_str().unwrap()]);
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("readable by others (mode 644)"), "{err}");
    std::fs::remove_dir_all(&dir).unwrap();
}

/// A rig CA and an agent certificate, made by the library the coordinator uses.
fn common_pki(dir: &std::path::Path) -> (String, String, String) {
    let pki = common::net::RigPki::new(dir.join("pki"));
    pki.init(&[]).unwrap();
    let (cert, key) = pki.issue_agent("camhost-0").unwrap();
    (
        pki.ca_cert().display().to_string(),
        cert.display().to_string(),
        key.display().to_string(),
    )
}
