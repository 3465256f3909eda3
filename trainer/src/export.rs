//! The actor as the car runs it: its weights out of the agent's flat buffer, written as ONNX.

use fastrlap_onnx::nets::{
    ActorWeights, Dense, FEATURES, HIDDEN, LayerNorm, ModelInfo, PROJECTION, PROPRIO,
};

use crate::agent::Agent;
use crate::engine::params::{self, ACTOR_OUT, actor, projection};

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
    use projection::*;
    let p = &agent.actor;
    let dense = |w: params::Seg, b: params::Seg, inputs: usize, outputs: usize| Dense {
        inputs,
        outputs,
        w: p[w.at(0)].to_vec(),
        b: p[b.at(0)].to_vec(),
    };
    let norm = |g: params::Seg, b: params::Seg| LayerNorm {
        gain: p[g.at(0)].to_vec(),
        bias: p[b.at(0)].to_vec(),
    };
    ActorWeights {
        feature_proj: dense(FEATURES_W, FEATURES_B, FEATURES, PROJECTION),
        feature_norm: norm(FEATURES_GAIN, FEATURES_BIAS),
        proprio_proj: dense(PROPRIO_W, PROPRIO_B, PROPRIO, PROJECTION),
        proprio_norm: norm(PROPRIO_GAIN, PROPRIO_BIAS),
        hidden1: dense(actor::MLP.w1, actor::MLP.b1, 2 * PROJECTION, HIDDEN),
        hidden2: dense(actor::MLP.w2, actor::MLP.b2, HIDDEN, HIDDEN),
        head: dense(actor::MLP.w3, actor::MLP.b3, HIDDEN, ACTOR_OUT),
    }
}
