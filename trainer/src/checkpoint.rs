//! Checkpoints: every network, target and optimiser tensor in one safetensors file, and the
//! counters beside it in JSON, so that a resumed run continues exactly where it stopped
//! (the update noise is derived from the seed and the update count).

use std::collections::HashMap;
use std::path::Path;

use anyhow::{Context, Result, bail};
use candle_core::Tensor;
use serde::{Deserialize, Serialize};

use crate::agent::{Agent, AgentConfig};

/// The counters and settings that go beside the tensors.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Counters {
    pub format: u32,
    pub seed: u64,
    pub updates: u64,
    pub actor_steps: u64,
    pub critic_steps: u64,
    pub temperature_steps: u64,
    pub config: AgentConfig,
}

fn tensors(agent: &Agent) -> HashMap<String, Tensor> {
    let mut map = HashMap::new();
    for (name, v) in agent.actor.params.0.iter().chain(&agent.critic.params.0) {
        map.insert(name.clone(), v.as_tensor().clone());
    }
    for (name, v) in &agent.target.params.0 {
        map.insert(format!("target.{name}"), v.as_tensor().clone());
    }
    map.insert(
        "temperature".into(),
        agent.log_temperature.as_tensor().clone(),
    );
    for (prefix, opt) in [
        ("actor_opt", &agent.actor_opt),
        ("critic_opt", &agent.critic_opt),
        ("temperature_opt", &agent.temperature_opt),
    ] {
        for (name, t) in opt.state() {
            map.insert(format!("{prefix}.{name}"), t);
        }
    }
    map
}

/// Writes `DIR/checkpoint.safetensors` and `DIR/checkpoint.json` (atomically: temp files
/// renamed into place).
pub fn save(agent: &Agent, dir: &Path) -> Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    let st = dir.join("checkpoint.safetensors");
    let js = dir.join("checkpoint.json");
    let tmp_st = dir.join("checkpoint.safetensors.partial");
    let tmp_js = dir.join("checkpoint.json.partial");
    candle_core::safetensors::save(&tensors(agent), &tmp_st)?;
    let counters = Counters {
        format: 1,
        seed: agent.seed,
        updates: agent.updates,
        actor_steps: agent.actor_opt.t,
        critic_steps: agent.critic_opt.t,
        temperature_steps: agent.temperature_opt.t,
        config: agent.config.clone(),
    };
    std::fs::write(&tmp_js, serde_json::to_string_pretty(&counters)?)?;
    std::fs::rename(&tmp_st, &st)?;
    std::fs::rename(&tmp_js, &js)?;
    Ok(())
}

/// Restores an agent saved by [`save`].
pub fn load(dir: &Path, device: &candle_core::Device) -> Result<Agent> {
    let js = dir.join("checkpoint.json");
    let counters: Counters = serde_json::from_str(
        &std::fs::read_to_string(&js).with_context(|| format!("cannot read {}", js.display()))?,
    )
    .with_context(|| format!("{} is not a fastrlap checkpoint", js.display()))?;
    if counters.format != 1 {
        bail!(
            "{}: checkpoint format {} is not 1",
            js.display(),
            counters.format
        );
    }
    let st = dir.join("checkpoint.safetensors");
    let saved = candle_core::safetensors::load(&st, device)
        .with_context(|| format!("cannot read {}", st.display()))?;
    let get = |name: &str| -> candle_core::Result<Tensor> {
        saved
            .get(name)
            .cloned()
            .ok_or_else(|| candle_core::Error::Msg(format!("{} lacks {name}", st.display())))
    };
    let mut agent = Agent::new(counters.config.clone(), counters.seed, device)?;
    let restore = |name: &str, v: &candle_core::Var| -> Result<()> {
        let t = get(name)?;
        if t.dims() != v.dims() {
            bail!(
                "{}: {name} has shape {:?}, expected {:?}",
                st.display(),
                t.dims(),
                v.dims()
            );
        }
        v.set(&t)?;
        Ok(())
    };
    for (name, v) in agent.actor.params.0.iter().chain(&agent.critic.params.0) {
        restore(name, v)?;
    }
    for (name, v) in &agent.target.params.0 {
        restore(&format!("target.{name}"), v)?;
    }
    restore("temperature", &agent.log_temperature)?;
    agent
        .actor_opt
        .restore(&|n| get(&format!("actor_opt.{n}")), counters.actor_steps)?;
    agent
        .critic_opt
        .restore(&|n| get(&format!("critic_opt.{n}")), counters.critic_steps)?;
    agent.temperature_opt.restore(
        &|n| get(&format!("temperature_opt.{n}")),
        counters.temperature_steps,
    )?;
    agent.updates = counters.updates;
    Ok(agent)
}
