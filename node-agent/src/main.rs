//! The node agent of the dual photography rig: one per camera host. It joins
//! the coordinator over QUIC (mutual TLS), exposes its cameras inside each
//! projector frame's display window, merges HDR brackets, tracks every camera
//! pixel's candidate blocks and returns compressed T columns.

mod agent;
mod camera;
mod process;

use clap::{Parser, Subcommand};
use std::path::PathBuf;

#[derive(Parser, Debug)]
#[command(
    name = "node-agent",
    version,
    about = "Dual photography rig node agent"
)]
struct Cli {
    /// Logs as JSON lines (to stderr).
    #[arg(long, global = true)]
    log_json: bool,
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Connect to the coordinator and serve captures.
    ///
    /// Examples:
    ///   node-agent run --config /etc/dual-photography/agent.toml
    ///   node-agent run --config agent-0.toml --once
    Run {
        /// The agent config (name, coordinator address, certificates, cameras).
        #[arg(long)]
        config: PathBuf,
        /// Exit after one capture instead of waiting for the next.
        #[arg(long)]
        once: bool,
    },
}

fn main() {
    let cli = Cli::parse();
    common::logging::init(cli.log_json);
    let result = match cli.command {
        Command::Run { config, once } => common::config::AgentConfig::load(&config)
            .map_err(anyhow::Error::from)
            .and_then(|cfg| tokio::runtime::Runtime::new()?.block_on(agent::run(cfg, once))),
    };
    if let Err(e) = result {
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}
