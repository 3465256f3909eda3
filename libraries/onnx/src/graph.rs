//! A small ONNX graph writer over the protobuf types of `onnx-protobuf`: named inputs and
//! outputs with a symbolic batch dimension, float initializers, and the handful of layers the
//! project's networks use.

use onnx_protobuf::attribute_proto::AttributeType;
use onnx_protobuf::tensor_proto::DataType;
use onnx_protobuf::tensor_shape_proto::{Dimension, dimension};
use onnx_protobuf::type_proto::{self, Tensor};
use onnx_protobuf::{
    AttributeProto, GraphProto, ModelProto, NodeProto, OperatorSetIdProto, StringStringEntryProto,
    TensorProto, TensorShapeProto, TypeProto, ValueInfoProto,
};
use protobuf::{EnumOrUnknown, Message, MessageField};

/// IR version written: ONNX Runtime 1.31 reads up to 13; 8 is what opset 17 needs.
pub const IR_VERSION: i64 = 8;
/// The default-domain opset the graphs use (LayerNormalization needs 17).
pub const OPSET: i64 = 17;
/// Name of the symbolic batch dimension.
pub const BATCH: &str = "N";

/// One dimension of an input or output.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Dim {
    /// The batch dimension, any size.
    Batch,
    Fixed(i64),
}

fn value_info(name: &str, dims: &[Dim]) -> ValueInfoProto {
    let shape = TensorShapeProto {
        dim: dims
            .iter()
            .map(|d| Dimension {
                value: Some(match d {
                    Dim::Batch => dimension::Value::DimParam(BATCH.to_string()),
                    Dim::Fixed(n) => dimension::Value::DimValue(*n),
                }),
                ..Default::default()
            })
            .collect(),
        ..Default::default()
    };
    ValueInfoProto {
        name: name.to_string(),
        type_: MessageField::some(TypeProto {
            value: Some(type_proto::Value::TensorType(Tensor {
                elem_type: DataType::FLOAT as i32,
                shape: MessageField::some(shape),
                ..Default::default()
            })),
            ..Default::default()
        }),
        ..Default::default()
    }
}

/// An integer attribute.
pub fn attr_int(name: &str, v: i64) -> AttributeProto {
    AttributeProto {
        name: name.to_string(),
        type_: EnumOrUnknown::new(AttributeType::INT),
        i: v,
        ..Default::default()
    }
}

/// An integer-list attribute.
pub fn attr_ints(name: &str, v: &[i64]) -> AttributeProto {
    AttributeProto {
        name: name.to_string(),
        type_: EnumOrUnknown::new(AttributeType::INTS),
        ints: v.to_vec(),
        ..Default::default()
    }
}

/// A float attribute.
pub fn attr_float(name: &str, v: f32) -> AttributeProto {
    AttributeProto {
        name: name.to_string(),
        type_: EnumOrUnknown::new(AttributeType::FLOAT),
        f: v,
        ..Default::default()
    }
}

/// Key-value pairs stored in the model (`metadata_props`).
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Metadata(pub Vec<(String, String)>);

/// Builds one graph; layers return the name of the tensor they produce.
#[derive(Debug, Default)]
pub struct GraphBuilder {
    graph: GraphProto,
    next: usize,
}

impl GraphBuilder {
    pub fn new(name: &str) -> GraphBuilder {
        GraphBuilder {
            graph: GraphProto {
                name: name.to_string(),
                ..Default::default()
            },
            next: 0,
        }
    }

    fn fresh(&mut self, prefix: &str) -> String {
        self.next += 1;
        format!("{prefix}_{}", self.next)
    }

    /// Declares a graph input.
    pub fn input(&mut self, name: &str, dims: &[Dim]) -> String {
        self.graph.input.push(value_info(name, dims));
        name.to_string()
    }

    /// Declares a graph output computed by `from`, under the name `name`.
    pub fn output(&mut self, from: &str, name: &str, dims: &[Dim]) {
        self.node("Identity", &[from], &[name], vec![]);
        self.graph.output.push(value_info(name, dims));
    }

    /// A float constant of shape `dims` (row-major data).
    pub fn initializer(&mut self, prefix: &str, dims: &[usize], data: &[f32]) -> String {
        assert_eq!(
            dims.iter().product::<usize>(),
            data.len(),
            "{prefix}: shape {dims:?} holds {} values, got {}",
            dims.iter().product::<usize>(),
            data.len()
        );
        let name = self.fresh(prefix);
        self.graph.initializer.push(TensorProto {
            name: name.clone(),
            dims: dims.iter().map(|&d| d as i64).collect(),
            data_type: DataType::FLOAT as i32,
            raw_data: data.iter().flat_map(|v| v.to_le_bytes()).collect(),
            ..Default::default()
        });
        name
    }

    /// An int64 constant (for shapes and slice bounds).
    pub fn initializer_i64(&mut self, prefix: &str, data: &[i64]) -> String {
        let name = self.fresh(prefix);
        self.graph.initializer.push(TensorProto {
            name: name.clone(),
            dims: vec![data.len() as i64],
            data_type: DataType::INT64 as i32,
            raw_data: data.iter().flat_map(|v| v.to_le_bytes()).collect(),
            ..Default::default()
        });
        name
    }

    /// Adds a node; returns its first output.
    pub fn node(
        &mut self,
        op: &str,
        inputs: &[&str],
        outputs: &[&str],
        attributes: Vec<AttributeProto>,
    ) -> String {
        let name = self.fresh(op);
        self.graph.node.push(NodeProto {
            name,
            op_type: op.to_string(),
            input: inputs.iter().map(|s| s.to_string()).collect(),
            output: outputs.iter().map(|s| s.to_string()).collect(),
            attribute: attributes,
            ..Default::default()
        });
        outputs[0].to_string()
    }

    /// A node with one fresh output.
    pub fn op(&mut self, op: &str, inputs: &[&str], attributes: Vec<AttributeProto>) -> String {
        let out = self.fresh(&op.to_lowercase());
        self.node(op, inputs, &[&out], attributes)
    }

    /// `x @ w + b` with `w` stored as [in, out].
    pub fn dense(
        &mut self,
        x: &str,
        w: &[f32],
        b: &[f32],
        inputs: usize,
        outputs: usize,
    ) -> String {
        let w = self.initializer("dense_w", &[inputs, outputs], w);
        let b = self.initializer("dense_b", &[outputs], b);
        self.op("Gemm", &[x, &w, &b], vec![])
    }

    /// Layer normalisation over the last axis with gain and bias.
    pub fn layer_norm(&mut self, x: &str, gain: &[f32], bias: &[f32], epsilon: f32) -> String {
        let g = self.initializer("ln_gain", &[gain.len()], gain);
        let b = self.initializer("ln_bias", &[bias.len()], bias);
        self.op(
            "LayerNormalization",
            &[x, &g, &b],
            vec![attr_int("axis", -1), attr_float("epsilon", epsilon)],
        )
    }

    /// A VALID-padded convolution, weights [out, in, k, k].
    pub fn conv(
        &mut self,
        x: &str,
        w: &[f32],
        b: &[f32],
        channels: (usize, usize),
        kernel: usize,
        stride: usize,
    ) -> String {
        let (cin, cout) = channels;
        let w = self.initializer("conv_w", &[cout, cin, kernel, kernel], w);
        let b = self.initializer("conv_b", &[cout], b);
        let k = kernel as i64;
        let s = stride as i64;
        self.op(
            "Conv",
            &[x, &w, &b],
            vec![
                attr_ints("kernel_shape", &[k, k]),
                attr_ints("strides", &[s, s]),
                attr_ints("pads", &[0, 0, 0, 0]),
            ],
        )
    }

    /// Columns `from..to` of a [N, C] tensor.
    pub fn columns(&mut self, x: &str, from: i64, to: i64) -> String {
        let starts = self.initializer_i64("starts", &[from]);
        let ends = self.initializer_i64("ends", &[to]);
        let axes = self.initializer_i64("axes", &[1]);
        self.op("Slice", &[x, &starts, &ends, &axes], vec![])
    }

    /// Clips `x` to [lo, hi].
    pub fn clip(&mut self, x: &str, lo: f32, hi: f32) -> String {
        let lo = self.initializer("clip_lo", &[], &[lo]);
        let hi = self.initializer("clip_hi", &[], &[hi]);
        self.op("Clip", &[x, &lo, &hi], vec![])
    }

    /// The serialised model.
    pub fn finish(self, doc: &str, metadata: &Metadata) -> Vec<u8> {
        let model = ModelProto {
            ir_version: IR_VERSION,
            opset_import: vec![OperatorSetIdProto {
                domain: String::new(),
                version: OPSET,
                ..Default::default()
            }],
            producer_name: "fastrlap".to_string(),
            producer_version: env!("CARGO_PKG_VERSION").to_string(),
            doc_string: doc.to_string(),
            graph: MessageField::some(self.graph),
            metadata_props: metadata
                .0
                .iter()
                .map(|(k, v)| StringStringEntryProto {
                    key: k.clone(),
                    value: v.clone(),
                    ..Default::default()
                })
                .collect(),
            ..Default::default()
        };
        model
            .write_to_bytes()
            .expect("an in-memory model always serialises")
    }
}
