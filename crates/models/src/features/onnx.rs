//! The part of an ONNX model XFeat's loader reads: the graph's nodes (op type, inputs, outputs,
//! integer attributes) and its float initializers. The message types are onnx.proto's, cut to
//! those fields (same numbers; prost skips the rest), so no build step or protoc is needed.

use super::cnn::unavailable;
use crate::error::Result;
use std::collections::HashMap;
use std::path::Path;

#[derive(Clone, PartialEq, prost::Message)]
pub struct ModelProto {
    #[prost(message, optional, tag = "7")]
    pub graph: Option<GraphProto>,
    #[prost(message, repeated, tag = "8")]
    pub opset_import: Vec<OperatorSetIdProto>,
}

#[derive(Clone, PartialEq, prost::Message)]
pub struct OperatorSetIdProto {
    #[prost(string, tag = "1")]
    pub domain: String,
    #[prost(int64, tag = "2")]
    pub version: i64,
}

#[derive(Clone, PartialEq, prost::Message)]
pub struct GraphProto {
    #[prost(message, repeated, tag = "1")]
    pub node: Vec<NodeProto>,
    #[prost(message, repeated, tag = "5")]
    pub initializer: Vec<TensorProto>,
}

#[derive(Clone, PartialEq, prost::Message)]
pub struct NodeProto {
    #[prost(string, repeated, tag = "1")]
    pub input: Vec<String>,
    #[prost(string, repeated, tag = "2")]
    pub output: Vec<String>,
    #[prost(string, tag = "3")]
    pub name: String,
    #[prost(string, tag = "4")]
    pub op_type: String,
    #[prost(message, repeated, tag = "5")]
    pub attribute: Vec<AttributeProto>,
}

#[derive(Clone, PartialEq, prost::Message)]
pub struct AttributeProto {
    #[prost(string, tag = "1")]
    pub name: String,
    #[prost(float, tag = "2")]
    pub f: f32,
    #[prost(int64, tag = "3")]
    pub i: i64,
    #[prost(bytes = "vec", tag = "4")]
    pub s: Vec<u8>,
    #[prost(int64, repeated, tag = "8")]
    pub ints: Vec<i64>,
}

#[derive(Clone, PartialEq, prost::Message)]
pub struct TensorProto {
    #[prost(int64, repeated, tag = "1")]
    pub dims: Vec<i64>,
    #[prost(int32, tag = "2")]
    pub data_type: i32,
    #[prost(float, repeated, tag = "4")]
    pub float_data: Vec<f32>,
    #[prost(string, tag = "8")]
    pub name: String,
    #[prost(bytes = "vec", tag = "9")]
    pub raw_data: Vec<u8>,
    /// 1 = the data is in an external file (not supported: XFeat's export is one file).
    #[prost(int32, tag = "14")]
    pub data_location: i32,
}

/// onnx.proto's `TensorProto.DataType.FLOAT`.
const FLOAT: i32 = 1;

impl NodeProto {
    pub fn ints(&self, name: &str) -> Option<&[i64]> {
        self.attribute.iter().find(|a| a.name == name).map(|a| a.ints.as_slice())
    }

    pub fn int(&self, name: &str) -> Option<i64> {
        self.attribute.iter().find(|a| a.name == name).map(|a| a.i)
    }

    pub fn string(&self, name: &str) -> Option<String> {
        self.attribute.iter().find(|a| a.name == name).map(|a| String::from_utf8_lossy(&a.s).into_owned())
    }
}

/// A model file read: its nodes in graph order, and its float initializers by name.
pub struct OnnxModel {
    pub opset: i64,
    pub nodes: Vec<NodeProto>,
    pub initializers: HashMap<String, (Vec<usize>, Vec<f32>)>,
}

impl OnnxModel {
    pub fn read(path: &Path) -> Result<OnnxModel> {
        let bytes = std::fs::read(path).map_err(|e| {
            if e.kind() == std::io::ErrorKind::NotFound {
                unavailable(path, "not found: the XFeat ONNX file is absent")
            } else {
                crate::Error::io(path, &e)
            }
        })?;
        let model: ModelProto = prost::Message::decode(bytes.as_slice())
            .map_err(|e| unavailable(path, format!("not an ONNX model: {e}")))?;
        let graph = model.graph.ok_or_else(|| unavailable(path, "the ONNX model has no graph"))?;
        let opset =
            model.opset_import.iter().filter(|o| o.domain.is_empty()).map(|o| o.version).max().unwrap_or(0);
        let mut initializers = HashMap::new();
        for t in graph.initializer {
            // Integer initializers (shapes, axes) belong to the keypoint extraction: skipped.
            if t.data_type != FLOAT {
                continue;
            }
            if t.data_location == 1 {
                return Err(unavailable(path, format!("initializer {} is stored outside the file", t.name)));
            }
            let dims: Vec<usize> = t.dims.iter().map(|&d| d.max(0) as usize).collect();
            let n: usize = dims.iter().product();
            let data: Vec<f32> = if !t.raw_data.is_empty() {
                t.raw_data.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect()
            } else {
                t.float_data
            };
            if data.len() != n {
                return Err(unavailable(
                    path,
                    format!("initializer {} has {} values for shape {dims:?}", t.name, data.len()),
                )
                .with("tensor", t.name));
            }
            initializers.insert(t.name, (dims, data));
        }
        Ok(OnnxModel { opset, nodes: graph.node, initializers })
    }
}
