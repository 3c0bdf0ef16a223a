//! XFeat (Potje et al., "XFeat: Accelerated Features for Lightweight Image Matching", CVPR 2024):
//! 64-d descriptors, a reliability heatmap and keypoint logits at 1/8 resolution, from the ONNX
//! export of the authors' weights (batch norm already folded into the convolutions).
//!
//! The ONNX graph is not run: its 27 convolutions are mapped onto XFeat's named layers by the
//! graph's structure (what each one reads, through which ReLU / Add / Resize / pooling), and every
//! kernel, stride, padding and weight shape is checked, so another network or export fails with
//! a message naming the node or initializer. The rest of the graph (NMS, top-k, sampling) is
//! keypoint extraction, not part of the dense maps.
//!
//! The network: grayscale (channel mean) of the RGB / 255 image resized (bilinear, half pixel)
//! to multiples of 32, instance-normalised; a 4-conv stem to 1/4 plus a 4x4 average-pool + 1x1
//! skip; conv blocks to 1/8 (x3), 1/16 (x4), 1/32 (x5); x3 + bilinear(x4) + bilinear(x5) through
//! a fusion block gives the descriptors (L2-normalised), a 1x1 head the reliability (sigmoid);
//! the keypoint head reads the normalised image's 8x8 cells as 64 channels.

use super::cnn::{self, Axis, Conv, Planes, Weights, unavailable};
use super::cnn_tensors::Placement;
use super::dense::{DenseBackend, LoadRequest, Loaded, LoadedFeatures};
use super::lift::{FeatureMap, View};
use super::onnx::{NodeProto, OnnxModel};
use crate::error::{Error, Result};
use image::RgbImage;
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

#[path = "xfeat_tensors.rs"]
mod tensors;

/// One convolution of the network: its name in the authors' module, shape, stride, and what it
/// reads in the graph (see [`signature`]).
struct Layer {
    name: &'static str,
    c_in: usize,
    c_out: usize,
    k: usize,
    stride: usize,
    reads: &'static str,
}

const fn l(
    name: &'static str,
    c_in: usize,
    c_out: usize,
    k: usize,
    stride: usize,
    reads: &'static str,
) -> Layer {
    Layer { name, c_in, c_out, k, stride, reads }
}

/// XFeat's convolutions in graph order.
const LAYERS: [Layer; 27] = [
    l("block1.0", 1, 4, 3, 1, "norm"),
    l("block1.1", 4, 8, 3, 2, "relu(conv0)"),
    l("block1.2", 8, 8, 3, 1, "relu(conv1)"),
    l("block1.3", 8, 24, 3, 2, "relu(conv2)"),
    l("skip1.1", 1, 24, 1, 1, "averagepool(norm)"),
    l("block2.0", 24, 24, 3, 1, "add(relu(conv3),conv4)"),
    l("block2.1", 24, 24, 3, 1, "relu(conv5)"),
    l("block3.0", 24, 64, 3, 2, "relu(conv6)"),
    l("block3.1", 64, 64, 3, 1, "relu(conv7)"),
    l("block3.2", 64, 64, 1, 1, "relu(conv8)"),
    l("block4.0", 64, 64, 3, 2, "relu(conv9)"),
    l("block4.1", 64, 64, 3, 1, "relu(conv10)"),
    l("block4.2", 64, 64, 3, 1, "relu(conv11)"),
    l("block5.0", 64, 128, 3, 2, "relu(conv12)"),
    l("block5.1", 128, 128, 3, 1, "relu(conv13)"),
    l("block5.2", 128, 128, 3, 1, "relu(conv14)"),
    l("block5.3", 128, 64, 1, 1, "relu(conv15)"),
    l("block_fusion.0", 64, 64, 3, 1, "add(add(relu(conv9),resize(relu(conv12))),resize(relu(conv16)))"),
    l("block_fusion.1", 64, 64, 3, 1, "relu(conv17)"),
    l("block_fusion.2", 64, 64, 1, 1, "relu(conv18)"),
    l("heatmap_head.0", 64, 64, 1, 1, "conv19"),
    l("heatmap_head.1", 64, 64, 1, 1, "relu(conv20)"),
    l("heatmap_head.2", 64, 1, 1, 1, "relu(conv21)"),
    l("keypoint_head.0", 64, 64, 1, 1, "shuffle(norm)"),
    l("keypoint_head.1", 64, 64, 1, 1, "relu(conv23)"),
    l("keypoint_head.2", 64, 64, 1, 1, "relu(conv24)"),
    l("keypoint_head.3", 64, 65, 1, 1, "relu(conv25)"),
];

/// The coarsest stride of the backbone: inputs are resized to multiples of it.
const MULTIPLE: usize = 32;
/// Pixels per descriptor cell.
pub const CELL: usize = 8;

/// What a tensor of the graph is, in terms of the ops that made it: `conv7`, `relu(conv7)`,
/// `add(a,b)`, `resize(x)`, `averagepool(x)`, `norm`; reshapes, transposes and slices collapse to
/// one `shuffle(x)` (the keypoint head's pixel unshuffle).
fn signature(
    name: &str,
    producers: &HashMap<&str, usize>,
    nodes: &[NodeProto],
    convs: &HashMap<usize, usize>,
) -> String {
    let Some(&i) = producers.get(name) else { return "input".into() };
    let n = &nodes[i];
    let arg = |k: usize| n.input.get(k).map_or("?".into(), |x| signature(x, producers, nodes, convs));
    match n.op_type.as_str() {
        "Conv" => format!("conv{}", convs[&i]),
        "InstanceNormalization" => "norm".into(),
        "Relu" | "Resize" | "AveragePool" => format!("{}({})", n.op_type.to_lowercase(), arg(0)),
        "Add" => format!("add({},{})", arg(0), arg(1)),
        "Reshape" | "Transpose" | "Slice" => {
            let inner = arg(0);
            if inner.starts_with("shuffle(") { inner } else { format!("shuffle({inner})") }
        }
        other => other.to_lowercase(),
    }
}

/// The checked convolution of one layer.
fn layer_conv(layer: &Layer, node: &NodeProto, w: &mut Weights) -> Result<Conv> {
    let at = |what: String| unavailable(w.file, format!("node {} ({}): {what}", node.name, layer.name));
    let (k, s, p) = (layer.k as i64, layer.stride as i64, (layer.k / 2) as i64);
    let checks = [
        ("kernel_shape", node.ints("kernel_shape").map(|v| v.to_vec()), vec![k, k]),
        ("strides", node.ints("strides").map(|v| v.to_vec()), vec![s, s]),
        ("pads", node.ints("pads").map(|v| v.to_vec()).or(Some(vec![0; 4])), vec![p; 4]),
        ("dilations", node.ints("dilations").map(|v| v.to_vec()).or(Some(vec![1, 1])), vec![1, 1]),
        ("group", Some(vec![node.int("group").unwrap_or(1).max(1)]), vec![1]),
    ];
    for (attr, got, want) in checks {
        if got.as_ref() != Some(&want) {
            return Err(at(format!("{attr} = {got:?}, expected {want:?}")).with("node", node.name.clone()));
        }
    }
    let (Some(wn), Some(bn)) = (node.input.get(1), node.input.get(2)) else {
        return Err(at("a convolution without weight and bias".into()).with("node", node.name.clone()));
    };
    let shape = [layer.c_out, layer.c_in, layer.k, layer.k];
    let weight = w.take(wn, &shape)?;
    let bias = w.take(bn, &[layer.c_out])?;
    Ok(Conv::new(weight, shape, Some(bias), layer.stride))
}

/// Dense outputs at 1/8 resolution (`rows x cols` cells of 8x8 pixels of the network's input).
#[derive(Debug, Clone)]
pub struct XfeatMaps {
    pub rows: usize,
    pub cols: usize,
    /// `(64, rows, cols)`, unit per cell.
    pub descriptors: Vec<f32>,
    /// `(rows, cols)` in (0, 1).
    pub reliability: Vec<f32>,
    /// `(65, rows, cols)`: the 64 pixels of each cell (row-major) and a "no keypoint" bin.
    pub keypoint_logits: Vec<f32>,
}

/// A loaded XFeat backbone.
#[derive(Debug, Clone)]
pub struct Xfeat {
    convs: Vec<Conv>,
    eps: f32,
    path: PathBuf,
    /// The network as tensors on a device, when it runs there instead of on the CPU kernels.
    on_device: Option<Arc<tensors::XfeatTensors>>,
}

impl Xfeat {
    pub fn load(path: &Path) -> Result<Xfeat> {
        let model = OnnxModel::read(path)?;
        let nodes = &model.nodes;
        let conv_nodes: Vec<usize> = (0..nodes.len()).filter(|&i| nodes[i].op_type == "Conv").collect();
        if conv_nodes.len() != LAYERS.len() {
            return Err(unavailable(
                path,
                format!(
                    "{} convolutions in the graph, XFeat has {}: not an XFeat export",
                    conv_nodes.len(),
                    LAYERS.len()
                ),
            ));
        }
        let convs: HashMap<usize, usize> = conv_nodes.iter().enumerate().map(|(k, &i)| (i, k)).collect();
        let producers: HashMap<&str, usize> = nodes
            .iter()
            .enumerate()
            .flat_map(|(i, n)| n.output.iter().map(move |o| (o.as_str(), i)))
            .collect();
        let norms: Vec<&NodeProto> = nodes.iter().filter(|n| n.op_type == "InstanceNormalization").collect();
        let [norm] = norms.as_slice() else {
            return Err(unavailable(path, "expected one InstanceNormalization (XFeat's input norm)"));
        };
        let eps = norm.attribute.iter().find(|a| a.name == "epsilon").map_or(1e-5, |a| a.f);
        let conv_inputs: std::collections::HashSet<String> =
            conv_nodes.iter().flat_map(|&i| nodes[i].input.iter().skip(1).cloned()).collect();
        let mut w = Weights { tensors: model.initializers, file: path, what: "XFeat ONNX export".into() };
        let mut out = Vec::with_capacity(LAYERS.len());
        for (layer, &i) in LAYERS.iter().zip(&conv_nodes) {
            let node = &nodes[i];
            let reads = node.input.first().map_or("?".into(), |x| signature(x, &producers, nodes, &convs));
            if reads != layer.reads {
                return Err(unavailable(
                    path,
                    format!(
                        "node {} should be XFeat's {} reading {}, but reads {reads}: not an XFeat export",
                        node.name, layer.name, layer.reads
                    ),
                )
                .with("node", node.name.clone()));
            }
            out.push(layer_conv(layer, node, &mut w)?);
        }
        // Every convolution's initializer was taken above; the others are keypoint extraction
        // constants.
        w.finish(|k| !conv_inputs.contains(k))?;
        Ok(Xfeat { convs: out, eps, path: path.to_path_buf(), on_device: None })
    }

    pub fn parameters(&self) -> usize {
        self.convs.iter().map(Conv::parameters).sum()
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Run on `device` in `dtype`: a GPU gets the network as candle tensors; the CPU keeps the
    /// project's kernels (f32 only: they are the faster path there).
    pub fn place(self, device: &candle_core::Device, dtype: candle_core::DType) -> Result<Xfeat> {
        if device.is_cpu() {
            return Ok(Xfeat { on_device: None, ..self });
        }
        self.on_tensors(device, dtype)
    }

    /// The network as candle tensors on any device, the CPU included (what tests and the bench
    /// compare with the CPU kernels).
    pub fn on_tensors(self, device: &candle_core::Device, dtype: candle_core::DType) -> Result<Xfeat> {
        let t = tensors::XfeatTensors::new(&self.convs, Placement::new(device, dtype)?)?;
        Ok(Xfeat { on_device: Some(Arc::new(t)), ..self })
    }

    /// Where the network runs (`cpu`, `cuda:N`) and in which precision.
    pub fn placement(&self) -> (String, &'static str) {
        match &self.on_device {
            Some(t) => (crate::device::device_name(&t.on.device), t.on.dtype.as_str()),
            None => ("cpu".into(), "f32"),
        }
    }

    /// The network's input size for an image: each side down to a multiple of 32 (XFeat's own
    /// preprocessing).
    pub fn input_size(w: usize, h: usize) -> (usize, usize) {
        ((w / MULTIPLE) * MULTIPLE, (h / MULTIPLE) * MULTIPLE)
    }

    /// The instance-normalised grayscale input `(1, H', W')`.
    fn input(&self, image: &RgbImage) -> Result<Planes> {
        let (w, h) = (image.width() as usize, image.height() as usize);
        let (wn, hn) = Self::input_size(w, h);
        if wn == 0 || hn == 0 {
            return Err(Error::invalid_argument(
                "image",
                format!("{w}x{h}"),
                "XFeat needs at least 32x32 pixels",
            ));
        }
        // Mean of the three channels before the resize (both are linear: the graph's order,
        // resize then mean, differs by rounding only).
        let mut g = Planes::zeros(1, h, w);
        for (i, p) in image.pixels().enumerate() {
            let [r, gr, b] = p.0.map(|v| v as f32 / 255.0);
            g.data[i] = (r + gr + b) / 3.0;
        }
        let mut x = if (wn, hn) == (w, h) {
            g
        } else {
            cnn::resample(&g, &Axis::half_pixel(h, hn), &Axis::half_pixel(w, wn))
        };
        let n = x.data.len() as f64;
        let mean = x.data.iter().map(|v| *v as f64).sum::<f64>() / n;
        let var = x.data.iter().map(|v| (*v as f64 - mean).powi(2)).sum::<f64>() / n;
        let (m, s) = (mean as f32, 1.0 / ((var as f32) + self.eps).sqrt());
        x.data.iter_mut().for_each(|v| *v = (*v - m) * s);
        Ok(x)
    }

    pub fn dense(&self, image: &RgbImage) -> Result<XfeatMaps> {
        // The input (grayscale, resize, instance norm) is one channel: made on the host either way.
        let x = self.input(image)?;
        if let Some(t) = &self.on_device {
            return t.dense(x);
        }
        let c = &self.convs;
        let run = |i: usize, x: &Planes, relu: bool| c[i].forward(x, relu);
        let mut y = run(0, &x, true)?;
        for i in 1..4 {
            y = run(i, &y, true)?;
        }
        cnn::add_in_place(&mut y, &run(4, &cnn::pool(&x, 4, false), false)?);
        let y = run(6, &run(5, &y, true)?, true)?;
        let x3 = run(9, &run(8, &run(7, &y, true)?, true)?, true)?;
        let x4 = run(12, &run(11, &run(10, &x3, true)?, true)?, true)?;
        let mut x5 = run(13, &x4, true)?;
        for i in 14..17 {
            x5 = run(i, &x5, true)?;
        }
        let (rows, cols) = (x3.h, x3.w);
        let mut f = x3;
        for coarse in [&x4, &x5] {
            let up =
                cnn::resample(coarse, &Axis::half_pixel(coarse.h, rows), &Axis::half_pixel(coarse.w, cols));
            cnn::add_in_place(&mut f, &up);
        }
        let feats = run(19, &run(18, &run(17, &f, true)?, true)?, false)?;
        let heat = run(22, &run(21, &run(20, &feats, true)?, true)?, false)?;
        let reliability = heat.data.into_iter().map(cnn::sigmoid).collect();
        let mut k = unshuffle(&x, CELL);
        for i in 23..26 {
            k = run(i, &k, true)?;
        }
        let keypoint_logits = run(26, &k, false)?.data;
        let mut descriptors = feats.data;
        cnn::normalise_columns(&mut descriptors, 64, rows * cols);
        Ok(XfeatMaps { rows, cols, descriptors, reliability, keypoint_logits })
    }
}

/// `(1, H, W)` -> `(s * s, H / s, W / s)`: channel `ky * s + kx` holds pixel (kx, ky) of each cell.
fn unshuffle(x: &Planes, s: usize) -> Planes {
    let (h, w) = (x.h / s, x.w / s);
    let mut out = Planes::zeros(s * s, h, w);
    for ky in 0..s {
        for kx in 0..s {
            let dst = &mut out.data[(ky * s + kx) * h * w..][..h * w];
            for y in 0..h {
                for xx in 0..w {
                    dst[y * w + xx] = x.data[(y * s + ky) * x.w + xx * s + kx];
                }
            }
        }
    }
    out
}

/// Image pixels per cell of the backend's map: the 1/8 descriptors are resampled (bilinear,
/// at pixel centres) onto a grid of this stride and renormalised, so lifting interpolates
/// between aligned cells instead of 8-pixel blocks offset by half a cell.
pub const CELL_STRIDE: usize = 4;

/// The 1/8 descriptors at image pixels `(x * stride, y * stride)` of a `w x h` image.
pub fn descriptor_map(m: &XfeatMaps, w: usize, h: usize, stride: usize) -> FeatureMap {
    let (nx, ny) = (w.div_ceil(stride), h.div_ceil(stride));
    // Pixel u of the image is (u + 0.5) * cols * 8 / w - 0.5 of the network's input, and
    // cell centres sit at 8 c + 3.5 there.
    let axis = |n: usize, len: usize, cells: usize| {
        let mut a = Axis::half_pixel(cells, len);
        let src: Vec<usize> = (0..n).map(|i| (i * stride).min(len - 1)).collect();
        a.i0 = src.iter().map(|&u| a.i0[u]).collect();
        a.i1 = src.iter().map(|&u| a.i1[u]).collect();
        a.f = src.iter().map(|&u| a.f[u]).collect();
        a
    };
    let grid = Planes { c: 64, h: m.rows, w: m.cols, data: m.descriptors.clone() };
    let mut up = cnn::resample(&grid, &axis(ny, h, m.rows), &axis(nx, w, m.cols));
    cnn::normalise_columns(&mut up.data, 64, nx * ny);
    let maps = super::alike::DenseMaps { dim: 64, rows: ny, cols: nx, descriptors: up.data, scores: vec![] };
    maps.feature_map(stride)
}

/// XFeat as a dense backend: its descriptors upsampled onto a [`CELL_STRIDE`] grid.
impl DenseBackend for Xfeat {
    fn feature_map(&self, view: &View, _voxel: f32, _at: &[(f64, f64)]) -> Result<FeatureMap> {
        let (w, h) = (view.image.width() as usize, view.image.height() as usize);
        let m = self.dense(&view.image)?;
        Ok(descriptor_map(&m, w, h, CELL_STRIDE))
    }
}

/// The loader of the table's row: the ONNX file, placed on `device` (XFeat has no variant).
pub fn load_backend(at: &LoadRequest) -> Result<Arc<dyn LoadedFeatures>> {
    let m = Xfeat::load(at.path)?.place(at.device, at.dtype)?;
    tracing::info!(file = %at.path.display(), "XFeat loaded");
    let (parameters, placed) = (m.parameters(), m.placement());
    Ok(Loaded::shared(m, at.path, parameters, placed))
}
