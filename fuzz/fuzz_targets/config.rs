//! Config files (`common::config`): arbitrary text parsed as a rig config and
//! as an agent config gives Ok or Err, never a panic. A rig config that parses
//! is what the coordinator sends agents at join (`to_toml`): that text parses
//! again to the same config. Nothing is read from disk; relative paths are
//! resolved against a fixed path that does not exist.
#![no_main]

use common::config::{AgentConfig, RigConfig};
use libfuzzer_sys::fuzz_target;
use std::path::Path;

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    let rig = Path::new("/nonexistent/dualphoto-fuzz/rig.toml");
    if let Ok(cfg) = RigConfig::parse(text, rig) {
        let _ = cfg.projector_size();
        let views = cfg.views();
        // Each call builds every view again: a few cameras are enough.
        for c in 0..cfg.cameras.len().min(4) {
            let _ = cfg.views_of(c);
        }
        let params = cfg.scene_params();
        assert_eq!(params.cameras.len(), views.len());
        let sent = cfg.to_toml();
        let back = RigConfig::parse(&sent, rig).unwrap_or_else(|e| {
            panic!("to_toml of a valid rig config does not parse: {e}\n{sent}")
        });
        assert_eq!(back.to_toml(), sent, "rig config round trip");
    }
    let agent = Path::new("/nonexistent/dualphoto-fuzz/agent.toml");
    if let Ok(cfg) = AgentConfig::parse(text, agent) {
        let text = cfg.to_toml();
        let back = AgentConfig::parse(&text, agent).unwrap_or_else(|e| {
            panic!("to_toml of a valid agent config does not parse: {e}\n{text}")
        });
        assert_eq!(back.to_toml(), text, "agent config round trip");
    }
});
