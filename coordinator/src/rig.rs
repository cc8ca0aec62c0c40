//! `coordinator rig ...` (the rig's certificate authority) and
//! `coordinator capture` (a capture of a configured rig).

use anyhow::{Context, Result};
use common::config::RigConfig;
use common::net::RigPki;
use std::path::{Path, PathBuf};

#[derive(clap::Subcommand, Debug)]
pub enum RigCommand {
    /// Create the rig CA and the coordinator's certificate in DIR.
    ///
    /// Example:
    ///   coordinator rig init /etc/dual-photography/pki --name rig-coordinator.lab
    Init {
        dir: PathBuf,
        /// Further DNS names for the coordinator's certificate.
        #[arg(long)]
        name: Vec<String>,
    },
    /// Issue an agent's certificate and key (files 0600) signed by the rig CA.
    ///
    /// Example:
    ///   coordinator rig issue-agent camhost-1 --pki /etc/dual-photography/pki
    IssueAgent {
        name: String,
        /// The rig's PKI directory.
        #[arg(long, default_value = "pki")]
        pki: PathBuf,
    },
}

pub fn run(cmd: RigCommand) -> Result<()> {
    match cmd {
        RigCommand::Init { dir, name } => {
            let pki = RigPki::new(&dir);
            pki.init(&name)?;
            eprintln!(
                "wrote the rig CA ({}, {}) and the coordinator's certificate ({}, {})",
                pki.ca_cert().display(),
                pki.ca_key().display(),
                pki.coordinator_cert().display(),
                pki.coordinator_key().display()
            );
            eprintln!("keep ca.key offline if you can: whoever holds it can admit agents");
        }
        RigCommand::IssueAgent { name, pki } => {
            let (cert, key) = RigPki::new(&pki).issue_agent(&name)?;
            eprintln!(
                "wrote {} and {}; copy them and {} to the agent's host",
                cert.display(),
                key.display(),
                RigPki::new(&pki).ca_cert().display()
            );
        }
    }
    Ok(())
}

pub fn capture(
    config: Option<&Path>,
    store: &Path,
    mode: crate::session::StoreMode,
    timing: Option<&Path>,
) -> Result<()> {
    use crate::session::StoreMode;
    let cfg = match (config, mode) {
        (Some(c), _) => RigConfig::load(c)?,
        (None, StoreMode::Resume) => {
            // The store's own rig config, with its paths as the capture had them.
            let s = common::store::Store::open(store)?;
            RigConfig::parse(s.latest_capture().1, &store.join("manifest.json"))?
        }
        (None, _) => anyhow::bail!("--config is needed to start or append a capture"),
    };
    let rt = tokio::runtime::Runtime::new()?;
    let outcome = rt.block_on(crate::session::capture(cfg, store, mode, None))?;
    eprintln!(
        "captured {} patterns, {} frames per camera in {:.1} s into {}",
        outcome.stats.patterns,
        outcome.stats.frames,
        outcome.stats.wall_s,
        store.display()
    );
    let retakes = outcome.frames.iter().filter(|f| f.attempt > 0).count();
    if retakes > 0 {
        eprintln!(
            "{retakes} frame showings were repeats (windows missed, frames lost, agents rejoining, {} brighter than their planned bracket)",
            outcome.stats.bracket_retakes
        );
    }
    for r in &outcome.rejoins {
        eprintln!(
            "agent {} was lost during {} ({}) and rejoined after {:.1} s; {} showings repeated for it",
            r.agent, r.during, r.reason, r.away_s, r.replayed
        );
    }
    for e in &outcome.camera_events {
        eprintln!(
            "agent {} camera {}: {} ({})",
            e.agent,
            e.camera,
            if e.available { "back" } else { "lost" },
            e.detail
        );
    }
    if let Some(t) = timing {
        std::fs::write(t, serde_json::to_string(&outcome.frames)?)
            .with_context(|| format!("writing {}", t.display()))?;
    }
    Ok(())
}
