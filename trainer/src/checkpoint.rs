//! Checkpoints: every network, target and optimiser tensor in one safetensors file, and the
//! counters beside it in JSON, so that a resumed run continues exactly where it stopped
//! (the update noise is derived from the seed and the update count).

use std::path::Path;

use anyhow::{Context, Result, bail};
use safetensors::tensor::{Dtype, SafeTensors, TensorView};
use serde::{Deserialize, Serialize};

use crate::agent::{Agent, AgentConfig};
use crate::engine::adam::Moments;
use crate::engine::params::{self, Named};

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

/// The one format written so far.
const FORMAT: u32 = 1;

/// A tensor by name, with its shape and values.
pub type NamedTensor = (String, Vec<usize>, Vec<f32>);

/// A checkpoint's tensors: the values of one by name, checked against its shape.
pub(crate) type Lookup<'a> = dyn Fn(&str, &[usize]) -> Result<Vec<f32>> + 'a;

/// Every tensor a checkpoint holds: the networks, the targets (`target.`), the
/// log-temperature and each optimiser's moments (`<opt>.adam.<name>`, [m; v]).
pub fn tensors(agent: &Agent) -> Vec<NamedTensor> {
    let mut out = Vec::new();
    let nets = [
        (
            "actor_opt",
            params::actor_tensors(),
            &agent.actor,
            &agent.actor_opt,
        ),
        (
            "critic_opt",
            params::critic_tensors(),
            &agent.critic,
            &agent.critic_opt,
        ),
    ];
    for (opt, tensors, values, moments) in &nets {
        push_net(&mut out, opt, tensors, values, moments);
    }
    push_target(&mut out, &agent.target);
    out.push(("temperature".into(), vec![1], vec![agent.log_temperature]));
    let o = &agent.temperature_opt;
    out.push((
        "temperature_opt.adam.temperature".into(),
        vec![2],
        vec![o.m[0], o.v[0]],
    ));
    out
}

/// Puts back what [`tensors`] took, and each optimiser's step count (actor, critic,
/// temperature).
pub(crate) fn restore(agent: &mut Agent, get: &Lookup, steps: (u64, u64, u64)) -> Result<()> {
    let actor = params::actor_tensors();
    restore_net(
        get,
        "actor_opt",
        &actor,
        &mut agent.actor,
        &mut agent.actor_opt,
    )?;
    let critic = params::critic_tensors();
    restore_net(
        get,
        "critic_opt",
        &critic,
        &mut agent.critic,
        &mut agent.critic_opt,
    )?;
    restore_target(get, &mut agent.target)?;
    agent.log_temperature = get("temperature", &[1])?[0];
    let mv = get("temperature_opt.adam.temperature", &[2])?;
    (agent.temperature_opt.m[0], agent.temperature_opt.v[0]) = (mv[0], mv[1]);
    (
        agent.actor_opt.t,
        agent.critic_opt.t,
        agent.temperature_opt.t,
    ) = steps;
    Ok(())
}

/// One network's tensors (`tensors` of `values`) and its optimiser's moments
/// (`<opt>.adam.<name>`, [m; v]) into `out`.
pub(crate) fn push_net(
    out: &mut Vec<NamedTensor>,
    opt: &str,
    tensors: &[Named],
    values: &[f32],
    moments: &Moments,
) {
    for t in tensors {
        out.push((t.name.clone(), t.shape.clone(), t.gather(values)));
        let mut mv = t.gather(&moments.m);
        mv.extend(t.gather(&moments.v));
        out.push((format!("{opt}.adam.{}", t.name), vec![mv.len()], mv));
    }
}

/// A critic's target network (`target.<name>`) into `out`.
pub(crate) fn push_target(out: &mut Vec<NamedTensor>, target: &[f32]) {
    for t in params::critic_tensors() {
        let values = t.gather(target);
        out.push((format!("target.{}", t.name), t.shape, values));
    }
}

/// Puts back what [`push_net`] took.
pub(crate) fn restore_net(
    get: &Lookup,
    opt: &str,
    tensors: &[Named],
    values: &mut [f32],
    moments: &mut Moments,
) -> Result<()> {
    for t in tensors {
        t.scatter(values, &get(&t.name, &t.shape)?);
        let mv = get(&format!("{opt}.adam.{}", t.name), &[2 * t.count()])?;
        let (m, v) = mv.split_at(t.count());
        t.scatter(&mut moments.m, m);
        t.scatter(&mut moments.v, v);
    }
    Ok(())
}

/// Puts back what [`push_target`] took.
pub(crate) fn restore_target(get: &Lookup, target: &mut [f32]) -> Result<()> {
    for t in params::critic_tensors() {
        t.scatter(target, &get(&format!("target.{}", t.name), &t.shape)?);
    }
    Ok(())
}

/// Writes `tensors` as a safetensors file (f32, little-endian).
pub fn write_safetensors(tensors: &[NamedTensor], path: &Path) -> Result<()> {
    let bytes: Vec<Vec<u8>> = tensors
        .iter()
        .map(|(_, _, values)| values.iter().flat_map(|v| v.to_le_bytes()).collect())
        .collect();
    let views = tensors
        .iter()
        .zip(&bytes)
        .map(|((name, shape, _), data)| {
            Ok((
                name.as_str(),
                TensorView::new(Dtype::F32, shape.clone(), data)?,
            ))
        })
        .collect::<Result<Vec<_>, safetensors::SafeTensorError>>()?;
    safetensors::serialize_to_file(views, None, path)
        .with_context(|| format!("cannot write {}", path.display()))
}

/// Writes `DIR/checkpoint.safetensors` and `DIR/checkpoint.json` (atomically: temp files
/// renamed into place).
pub fn save(agent: &Agent, dir: &Path) -> Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    let st = dir.join("checkpoint.safetensors");
    let js = dir.join("checkpoint.json");
    let tmp_st = dir.join("checkpoint.safetensors.partial");
    let tmp_js = dir.join("checkpoint.json.partial");
    write_safetensors(&tensors(agent), &tmp_st)?;
    let (actor_steps, critic_steps, temperature_steps) = agent.optimizer_steps();
    let counters = Counters {
        format: FORMAT,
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
    if counters.format != FORMAT {
        bail!(
            "{}: checkpoint format {} is not {FORMAT}, the one this trainer reads: resume \
             it with the trainer that wrote it, or move the folder {} aside to start afresh",
            js.display(),
            counters.format,
            dir.display()
        );
    }
    let mut agent = Agent::new(counters.config.clone(), counters.seed);
    let steps = (
        counters.actor_steps,
        counters.critic_steps,
        counters.temperature_steps,
    );
    read_safetensors(&dir.join("checkpoint.safetensors"), |get| {
        restore(&mut agent, get, steps)
    })?;
    agent.updates = counters.updates;
    Ok(agent)
}

/// Reads the safetensors file `path` and hands `take` its tensors by name, each checked
/// to be f32 of the shape asked for.
pub(crate) fn read_safetensors<T>(
    path: &Path,
    take: impl FnOnce(&Lookup) -> Result<T>,
) -> Result<T> {
    let bytes = std::fs::read(path).with_context(|| format!("cannot read {}", path.display()))?;
    let saved = SafeTensors::deserialize(&bytes)
        .with_context(|| format!("{} is not a safetensors file", path.display()))?;
    let get = |name: &str, shape: &[usize]| -> Result<Vec<f32>> {
        let t = saved
            .tensor(name)
            .with_context(|| format!("{} lacks {name}", path.display()))?;
        if t.shape() != shape {
            bail!(
                "{}: {name} has shape {:?}, expected {shape:?}",
                path.display(),
                t.shape()
            );
        }
        if t.dtype() != Dtype::F32 {
            bail!("{}: {name} is {:?}, not f32", path.display(), t.dtype());
        }
        Ok(t.data()
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes(b.try_into().expect("4 bytes")))
            .collect())
    };
    take(&get)
}
