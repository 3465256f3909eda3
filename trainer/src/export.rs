//! The actor as the car runs it: its weights out of the agent's flat buffer, written as ONNX.

use fastrlap_onnx::arch::{Layer, PROJECTIONS};
use fastrlap_onnx::nets::{ActorWeights, Dense, LayerNorm, ModelInfo};

use crate::agent::Agent;
use crate::engine::params::{NormedDense, actor, projection};

/// The actor as an ONNX model (the project's writer), with its version.
pub fn export_actor(agent: &Agent, version: u64, note: &str) -> Vec<u8> {
    actor_weights(agent).to_onnx(&ModelInfo {
        version,
        description: format!(
            "fastrlap actor, RLPD after {} updates{}",
            agent.updates,
            if note.is_empty() {
                String::new()
            } else {
                format!("; {note}")
            }
        ),
    })
}

/// The actor as plain weights, for the ONNX writer.
pub fn actor_weights(agent: &Agent) -> ActorWeights {
    let p = &agent.actor;
    let dense = |l: &Layer, at: &NormedDense| Dense {
        inputs: l.inputs,
        outputs: l.outputs,
        w: p[at.w.at(0)].to_vec(),
        b: p[at.b.at(0)].to_vec(),
    };
    let norm = |at: &NormedDense| LayerNorm {
        gain: p[at.gain.at(0)].to_vec(),
        bias: p[at.bias.at(0)].to_vec(),
    };
    let [features, proprio] = &projection::LAYERS;
    let [hidden1, hidden2, head] = &actor::MLP.segs;
    let [lf, lp] = &PROJECTIONS;
    let [l1, l2, l3] = &actor::MLP.layers;
    ActorWeights {
        feature_proj: dense(lf, features),
        feature_norm: norm(features),
        proprio_proj: dense(lp, proprio),
        proprio_norm: norm(proprio),
        hidden1: dense(l1, hidden1),
        hidden2: dense(l2, hidden2),
        head: dense(l3, head),
    }
}
