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

/// Every tensor a checkpoint holds, by name.
pub(crate) fn tensors(agent: &Agent) -> candle_core::Result<HashMap<String, Tensor>> {
    agent
        .tensors()
        .into_iter()
        .map(|(name, shape, values)| {
            let t = Tensor::from_vec(values, shape, &candle_core::Device::Cpu)?;
            Ok((name, t))
        })
        .collect()
}

/// Writes `DIR/checkpoint.safetensors` and `DIR/checkpoint.json` (atomically: temp files
/// renamed into place).
pub fn save(agent: &Agent, dir: &Path) -> Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    let st = dir.join("checkpoint.safetensors");
    let js = dir.join("checkpoint.json");
    let tmp_st = dir.join("checkpoint.safetensors.partial");
    let tmp_js = dir.join("checkpoint.json.partial");
    candle_core::safetensors::save(&tensors(agent)?, &tmp_st)?;
    let (actor_steps, critic_steps, temperature_steps) = agent.optimizer_steps();
    let counters = Counters {
        format: 1,
        seed: agent.seed,
        updates: agent.updates,
        actor_steps,
        critic_steps,
        temperature_steps,
        config: agent.config.clone(),
    };
    std::fs::write(&tmp_js, serde_json::to_string_pretty(&counters)?)?;
    std::fs::rename(&tmp_st, &st)?;
    std::fs::rename(&tmp_js, &js)?;
    Ok(())
}

/// Restores an agent saved by [`save`].
pub fn load(dir: &Path) -> Result<Agent> {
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
    let saved = candle_core::safetensors::load(&st, &candle_core::Device::Cpu)
        .with_context(|| format!("cannot read {}", st.display()))?;
    let get = |name: &str, shape: &[usize]| -> Result<Vec<f32>> {
        let t = saved
            .get(name)
            .with_context(|| format!("{} lacks {name}", st.display()))?;
        if t.dims() != shape {
            bail!(
                "{}: {name} has shape {:?}, expected {shape:?}",
                st.display(),
                t.dims()
            );
        }
        t.flatten_all()?
            .to_vec1::<f32>()
            .with_context(|| format!("{}: {name} is not f32", st.display()))
    };
    let mut agent = Agent::new(counters.config.clone(), counters.seed);
    agent.restore(
        &get,
        (
            counters.actor_steps,
            counters.critic_steps,
            counters.temperature_steps,
        ),
    )?;
    agent.updates = counters.updates;
    Ok(agent)
}
