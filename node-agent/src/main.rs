//! The `node-agent` binary: `run` serves captures; `list-cameras` and
//! `test-camera` check the cameras this host sees (built with `--features aravis`).

use node_agent::agent;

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
    /// List the GenICam cameras Aravis finds (GigE Vision discovery on every
    /// interface, USB3 Vision), with the ids a config's `device` takes.
    ///
    /// Examples:
    ///   node-agent list-cameras
    ///   node-agent list-cameras --address 192.168.10.21
    ListCameras {
        /// Also open the camera at this address (or serial, or id) and show its
        /// features, for cameras discovery does not reach.
        #[arg(long)]
        address: Option<String>,
    },
    /// Open the agent config's camera, expose a bracket with the software
    /// trigger and print what came back (size, status, mean level per exposure).
    ///
    /// Examples:
    ///   node-agent test-camera --config agent.toml --camera cam0
    ///   node-agent test-camera --config agent.toml --camera cam0 --exposure-us 1000,4000
    TestCamera {
        #[arg(long)]
        config: PathBuf,
        /// The camera's name in the agent config.
        #[arg(long)]
        camera: String,
        /// The bracket, microseconds.
        #[arg(long, value_delimiter = ',', default_value = "1000,4000,16000")]
        exposure_us: Vec<u32>,
        /// The rig sensor depth the frames are scaled to.
        #[arg(long, default_value_t = 12)]
        sensor_bits: u8,
    },
}

fn main() {
    let cli = Cli::parse();
    common::logging::init(cli.log_json);
    let result = match cli.command {
        Command::Run { config, once } => common::config::AgentConfig::load(&config)
            .map_err(anyhow::Error::from)
            .and_then(|cfg| {
                // One thread: an agent's network work is a few messages a
                // frame, and a second worker mostly woke the first (16 agents
                // on 2 cores: 13% less CPU in three pairs, the wall time lower
                // in 8 of 11, by less than the VM's spread). Cameras and
                // processing have threads of their own.
                tokio::runtime::Builder::new_current_thread()
                    .enable_all()
                    .build()?
                    .block_on(agent::run(cfg, once))
            }),
        Command::ListCameras { address } => list_cameras(address),
        Command::TestCamera {
            config,
            camera,
            exposure_us,
            sensor_bits,
        } => test_camera(&config, &camera, &exposure_us, sensor_bits),
    };
    if let Err(e) = result {
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}

#[cfg(feature = "aravis")]
fn list_cameras(address: Option<String>) -> anyhow::Result<()> {
    node_agent::gige::list_cameras(address.as_deref())
}

#[cfg(feature = "aravis")]
fn test_camera(
    config: &std::path::Path,
    camera: &str,
    exposures: &[u32],
    bits: u8,
) -> anyhow::Result<()> {
    let cfg = common::config::AgentConfig::load(config)?;
    let cam = cfg
        .cameras
        .iter()
        .find(|c| c.name == camera)
        .ok_or_else(|| anyhow::anyhow!("{}: no camera '{camera}'", config.display()))?;
    node_agent::gige::test_camera(cam, exposures, bits)
}

#[cfg(not(feature = "aravis"))]
fn list_cameras(_: Option<String>) -> anyhow::Result<()> {
    anyhow::bail!("this node-agent was built without camera drivers: build it with --features aravis (needs libaravis-dev)")
}

#[cfg(not(feature = "aravis"))]
fn test_camera(_: &std::path::Path, _: &str, _: &[u32], _: u8) -> anyhow::Result<()> {
    list_cameras(None)
}
