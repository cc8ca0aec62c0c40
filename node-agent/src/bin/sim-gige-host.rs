//! The simulated GigE Vision camera host: Aravis fake cameras showing the
//! simulated scene under the coordinator's schedule (see
//! `node_agent::fake_gige`).
//!
//! Example:
//!   sim-gige-host --config configs/sim-gige-host.toml

use clap::Parser;
use std::path::PathBuf;

#[derive(Parser, Debug)]
#[command(
    name = "sim-gige-host",
    version,
    about = "Simulated GigE Vision camera host"
)]
struct Cli {
    /// The host config: its name and certificates, the coordinator, the cameras
    /// (rig camera, IP address, serial, size).
    #[arg(long)]
    config: PathBuf,
    /// Logs as JSON lines (to stderr).
    #[arg(long)]
    log_json: bool,
}

fn main() {
    let cli = Cli::parse();
    common::logging::init(cli.log_json);
    let r = node_agent::fake_gige::HostConfig::load(&cli.config)
        .and_then(|cfg| tokio::runtime::Runtime::new()?.block_on(node_agent::fake_gige::run(cfg)));
    if let Err(e) = r {
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}
