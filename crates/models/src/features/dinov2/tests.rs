//! DINOv2 loading, parity and upsampling, on the committed fixtures.

use super::upsample::grid_coord;
use super::*;
use crate::error::ErrorCode;

const D: usize = 4;

fn arch(depth: usize) -> Arch {
    Arch { dim: D, depth, heads: 2, eps: 1e-6, gelu: Gelu::Tanh }
}

/// Deterministic distinct values, so a swapped or transposed tensor shows.
fn filled(shape: &[usize], seed: usize) -> Tensor {
    let n: usize = shape.iter().product();
    let v: Vec<f32> =
        (0..n).map(|i| (((i * 7919 + seed * 104729) % 1000) as f32 / 1000.0 - 0.5) * 0.2).collect();
    Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
}

/// A transformers-layout `Dinov2Model` state dict of width `D`.
fn transformers_weights(depth: usize) -> HashMap<String, Tensor> {
    transformers_weights_of(D, depth)
}

fn transformers_weights_of(d: usize, depth: usize) -> HashMap<String, Tensor> {
    let mut m: Vec<(String, Vec<usize>)> = vec![
        ("embeddings.cls_token".into(), vec![1, 1, d]),
        ("embeddings.mask_token".into(), vec![1, d]),
        ("embeddings.position_embeddings".into(), vec![1, POSITIONS, d]),
        ("embeddings.patch_embeddings.projection.weight".into(), vec![d, 3, 14, 14]),
        ("embeddings.patch_embeddings.projection.bias".into(), vec![d]),
        ("layernorm.weight".into(), vec![d]),
        ("layernorm.bias".into(), vec![d]),
    ];
    for i in 0..depth {
        let p = format!("encoder.layer.{i}.");
        for (n, s) in [
            ("norm1.weight", vec![d]),
            ("norm1.bias", vec![d]),
            ("attention.attention.query.weight", vec![d, d]),
            ("attention.attention.query.bias", vec![d]),
            ("attention.attention.key.weight", vec![d, d]),
            ("attention.attention.key.bias", vec![d]),
            ("attention.attention.value.weight", vec![d, d]),
            ("attention.attention.value.bias", vec![d]),
            ("attention.output.dense.weight", vec![d, d]),
            ("attention.output.dense.bias", vec![d]),
            ("layer_scale1.lambda1", vec![d]),
            ("norm2.weight", vec![d]),
            ("norm2.bias", vec![d]),
            ("mlp.fc1.weight", vec![4 * d, d]),
            ("mlp.fc1.bias", vec![4 * d]),
            ("mlp.fc2.weight", vec![d, 4 * d]),
            ("mlp.fc2.bias", vec![d]),
            ("layer_scale2.lambda1", vec![d]),
        ] {
            m.push((format!("{p}{n}"), s));
        }
    }
    m.into_iter().enumerate().map(|(i, (n, s))| (n, filled(&s, i))).collect()
}

fn config(depth: usize) -> serde_json::Value {
    serde_json::json!({
        "model_type": "dinov2", "hidden_size": D, "num_hidden_layers": depth,
        "num_attention_heads": 2, "mlp_ratio": 4, "hidden_act": "gelu_pytorch_tanh",
        "layer_norm_eps": 1e-6, "image_size": 518, "patch_size": 14, "use_swiglu_ffn": false
    })
}

fn folder(weights: &HashMap<String, Tensor>, config: Option<&serde_json::Value>) -> tempfile::TempDir {
    let dir = tempfile::tempdir().unwrap();
    candle_core::safetensors::save(weights, dir.path().join("model.safetensors")).unwrap();
    if let Some(c) = config {
        std::fs::write(dir.path().join("config.json"), c.to_string()).unwrap();
    }
    dir
}

fn values(t: &Tensor) -> Vec<f32> {
    t.flatten_all().unwrap().to_vec1().unwrap()
}

#[test]
fn transformers_keys_map_onto_candle_layout_with_fused_qkv() {
    let w = transformers_weights(2);
    let a = arch(2);
    let m = from_transformers(w.clone(), &a, Path::new("model.safetensors")).unwrap();
    let mut want: Vec<String> = candle_shapes(&a).into_iter().map(|(n, _)| n).collect();
    let mut got: Vec<String> = m.keys().cloned().collect();
    want.sort();
    got.sort();
    assert_eq!(got, want);
    let q = &w["encoder.layer.1.attention.attention.query.weight"];
    let k = &w["encoder.layer.1.attention.attention.key.weight"];
    let v = &w["encoder.layer.1.attention.attention.value.weight"];
    let fused = Tensor::cat(&[q, k, v], 0).unwrap();
    assert_eq!(values(&m["blocks.1.attn.qkv.weight"]), values(&fused));
    let qb = values(&w["encoder.layer.0.attention.attention.query.bias"]);
    assert_eq!(values(&m["blocks.0.attn.qkv.bias"])[..D], qb[..]);
    assert_eq!(values(&m["blocks.0.ls2.gamma"]), values(&w["encoder.layer.0.layer_scale2.lambda1"]));
    assert_eq!(values(&m["pos_embed"]), values(&w["embeddings.position_embeddings"]));
    assert_eq!(values(&m["norm.bias"]), values(&w["layernorm.bias"]));
}

#[test]
fn eps_is_moved_into_the_residual_stream_scale() {
    let w = transformers_weights(1);
    let a = arch(1);
    let m = from_transformers(w.clone(), &a, Path::new("m")).unwrap();
    let t = adapt_to_candle(m, &a).unwrap();
    let s = 10f32.sqrt(); // sqrt(1e-5 / 1e-6)
    let lam = values(&w["encoder.layer.0.layer_scale1.lambda1"]);
    for (g, l) in values(&t["blocks.0.ls1.gamma"]).iter().zip(&lam) {
        assert!((g - l * s).abs() < 1e-6, "{g} vs {l} * {s}");
    }
    let cls = values(&w["embeddings.cls_token"]);
    assert!((values(&t["cls_token"])[0] - cls[0] * s).abs() < 1e-6);
    // LayerNorm parameters are untouched.
    assert_eq!(values(&t["blocks.0.norm1.weight"]), values(&w["encoder.layer.0.norm1.weight"]));
    assert_eq!(t["head.weight"].dims(), &[HEAD_CLASSES, 2 * D]);
}

#[test]
fn hub_layout_loads_and_runs_like_the_transformers_layout() {
    // 64 wide (hub checkpoints carry no config: heads come from DINOv2's 64-wide heads).
    let d = 64;
    let w = transformers_weights_of(d, 1);
    let mut c = config(1);
    c["hidden_size"] = serde_json::json!(d);
    c["num_attention_heads"] = serde_json::json!(1);
    c["hidden_act"] = serde_json::json!("gelu");
    let hf = folder(&w, Some(&c));
    let a = Arch { dim: d, depth: 1, heads: 1, eps: 1e-6, gelu: Gelu::Erf };
    // The same weights under torch-hub names, with the tensors a hub file has and gpcr skips.
    let mut hub = from_transformers(w, &a, Path::new("m")).unwrap();
    hub.insert("mask_token".into(), filled(&[1, d], 1));
    hub.insert("head.weight".into(), filled(&[10, 2 * d], 2));
    let hub_dir = folder(&hub, None);
    let (m_hf, m_hub) =
        (Dinov2::load(hf.path(), &Device::Cpu).unwrap(), Dinov2::load(hub_dir.path(), &Device::Cpu).unwrap());
    assert_eq!(m_hf.arch(), m_hub.arch());
    assert_eq!(*m_hub.arch(), a);
    // A non-square image: resized to the model's square, 37x37 tokens back.
    let img = RgbImage::from_fn(60, 40, |x, y| image::Rgb([(x * 4) as u8, (y * 6) as u8, 99]));
    let (g1, g2) = (m_hf.patch_features(&img).unwrap(), m_hub.patch_features(&img).unwrap());
    assert_eq!((g1.grid_h, g1.grid_w, g1.dim), (GRID, GRID, d));
    assert!(g1.data.iter().all(|v| v.is_finite()));
    assert_eq!(g1.data, g2.data);
    // Inputs candle would run with interpolated position embeddings are refused.
    let small = Tensor::zeros((1, 3, 224, 224), DType::F32, &Device::Cpu).unwrap();
    assert_eq!(m_hf.patch_tokens(&small).unwrap_err().code, ErrorCode::InvalidArgument);
    let empty = RgbImage::new(0, 5);
    assert_eq!(m_hf.patch_features(&empty).unwrap_err().code, ErrorCode::InvalidArgument);

    hub.insert("register_tokens".into(), filled(&[1, 4, d], 4));
    let e = Dinov2::load(folder(&hub, None).path(), &Device::Cpu).unwrap_err();
    assert!(e.message.contains("register_tokens"), "{}", e.message);
    // A hub file whose width is not a multiple of 64 cannot tell its head count.
    let narrow = from_transformers(transformers_weights(1), &arch(1), Path::new("m")).unwrap();
    let e = Dinov2::load(folder(&narrow, None).path(), &Device::Cpu).unwrap_err();
    assert_eq!(e.code, ErrorCode::ModelUnavailable);
    assert!(e.message.contains("cls_token"), "{}", e.message);
}

#[test]
fn cpu_forward_matches_candle_transformers_blocks() {
    // The two forwards on one tanh-GELU checkpoint (the GELU both compute), 64 wide, 2
    // heads, 2 blocks, weights at scales where every part of a block matters.
    let d = 64;
    let mut w = transformers_weights_of(d, 2);
    for (name, t) in w.iter_mut() {
        if name.contains("lambda1") {
            *t = (t.abs().unwrap() + 0.1).unwrap();
        }
    }
    let mut c = config(2);
    c["hidden_size"] = serde_json::json!(d);
    let dir = folder(&w, Some(&c));
    let (cpu, cdl) = (
        Dinov2::load_on(dir.path(), &Device::Cpu, false, DType::F32).unwrap(),
        Dinov2::load_on(dir.path(), &Device::Cpu, true, DType::F32).unwrap(),
    );
    assert!(matches!(cpu.model, Net::Cpu(_)) && matches!(cdl.model, Net::Candle(_)));
    let img = RgbImage::from_fn(518, 518, |x, y| {
        image::Rgb([(x % 251) as u8, (y * 3 % 256) as u8, ((x ^ y) % 256) as u8])
    });
    let (a, b) = (cpu.patch_features(&img).unwrap().data, cdl.patch_features(&img).unwrap().data);
    let num: f64 = a.iter().zip(&b).map(|(x, y)| ((x - y) as f64).powi(2)).sum();
    let den: f64 = b.iter().map(|y| (*y as f64).powi(2)).sum();
    let e = (num / den).sqrt();
    assert!(e < 1e-5, "relative L2 {e:.3e}");
}

#[test]
fn missing_folder_weights_and_tensors_are_model_unavailable() {
    let e = Dinov2::load(Path::new("/nonexistent/dinov2-small"), &Device::Cpu).unwrap_err();
    assert_eq!(e.code, ErrorCode::ModelUnavailable);
    assert!(e.message.contains("/nonexistent/dinov2-small") && e.message.contains("absent"), "{}", e.message);

    let empty = tempfile::tempdir().unwrap();
    let e = Dinov2::load(empty.path(), &Device::Cpu).unwrap_err();
    assert_eq!(e.code, ErrorCode::ModelUnavailable);
    assert!(e.message.contains("model.safetensors"), "{}", e.message);

    let mut w = transformers_weights(1);
    w.remove("encoder.layer.0.attention.attention.key.weight");
    let dir = folder(&w, Some(&config(1)));
    let e = Dinov2::load(dir.path(), &Device::Cpu).unwrap_err();
    assert_eq!(e.code, ErrorCode::ModelUnavailable);
    assert!(e.message.contains("encoder.layer.0.attention.attention.key.weight"), "{}", e.message);
    assert!(e.message.contains("model.safetensors"), "{}", e.message);

    let mut w = transformers_weights(1);
    w.insert("encoder.layer.0.mlp.fc1.weight".into(), filled(&[3 * D, D], 0));
    let e = Dinov2::load(folder(&w, Some(&config(1))).path(), &Device::Cpu).unwrap_err();
    assert!(e.message.contains("[12, 4]") && e.message.contains("[16, 4]"), "{}", e.message);

    let mut w = transformers_weights(1);
    w.insert("embeddings.register_tokens".into(), filled(&[1, 4, D], 0));
    let e = Dinov2::load(folder(&w, Some(&config(1))).path(), &Device::Cpu).unwrap_err();
    assert!(e.message.contains("embeddings.register_tokens"), "{}", e.message);

    // Weights for one block, config for two.
    let e =
        Dinov2::load(folder(&transformers_weights(1), Some(&config(2))).path(), &Device::Cpu).unwrap_err();
    assert!(e.message.contains("encoder.layer.1."), "{}", e.message);

    let e = Dinov2::load(folder(&transformers_weights(1), None).path(), &Device::Cpu).unwrap_err();
    assert_eq!(e.code, ErrorCode::ModelUnavailable);
    assert!(e.message.contains("config.json"), "{}", e.message);
}

#[test]
fn configs_candle_cannot_run_are_refused_by_field() {
    let w = transformers_weights(1);
    for (field, value) in [
        ("patch_size", serde_json::json!(16)),
        ("image_size", serde_json::json!(224)),
        ("image_size", serde_json::json!([518, 448])),
        ("use_swiglu_ffn", serde_json::json!(true)),
        ("mlp_ratio", serde_json::json!(2)),
        ("hidden_act", serde_json::json!("relu")),
        ("layer_norm_eps", serde_json::json!(0.0)),
        ("num_attention_heads", serde_json::json!(3)),
        ("qkv_bias", serde_json::json!(false)),
        ("model_type", serde_json::json!("dinov2_with_registers")),
    ] {
        let mut c = config(1);
        c[field] = value.clone();
        let e = Dinov2::load(folder(&w, Some(&c)).path(), &Device::Cpu).unwrap_err();
        assert_eq!(e.code, ErrorCode::ModelUnavailable, "{field}");
        assert_eq!(e.details["field"], field, "{field} = {value}: {}", e.message);
        assert!(e.message.contains("config.json"), "{}", e.message);
    }
    let mut c = config(1);
    c["hidden_size"] = serde_json::json!("wide");
    let e = Dinov2::load(folder(&w, Some(&c)).path(), &Device::Cpu).unwrap_err();
    assert!(e.message.contains("not a valid transformers Dinov2Config"), "{}", e.message);
    // transformers' defaults: omitted fields mean image_size 224, which candle cannot run.
    let e = Dinov2::load(folder(&w, Some(&serde_json::json!({"hidden_size": D}))).path(), &Device::Cpu)
        .unwrap_err();
    assert_eq!(e.details["field"], "image_size");
    // Accepted activations, with the GELU flavour recorded.
    let mut c = config(1);
    c["hidden_act"] = serde_json::json!("gelu");
    let m = Dinov2::load(folder(&w, Some(&c)).path(), &Device::Cpu).unwrap();
    assert_eq!(m.arch().gelu, Gelu::Erf);
}

#[test]
fn upsampling_maps_the_square_grid_back_onto_the_view() {
    // A grid whose one feature is its x coordinate plus 1 (dim 2 with a constant second
    // component keeps the normalisation from erasing it): bilinear reproduces linear data.
    let g = 37;
    let data: Vec<f32> = (0..g * g).flat_map(|i| [(i % g) as f32 + 1.0, 1.0]).collect();
    let grid = PatchGrid { grid_h: g, grid_w: g, dim: 2, data };
    let (w, h) = (640, 480);
    let map = upsample(&grid, w, h, 4);
    assert_eq!((map.width, map.height, map.dim), (160, 120, 2));
    assert!(map.valid.iter().all(|v| *v));
    for cx in [0u32, 1, 40, 80, 159] {
        let u = (cx * 4) as f64;
        let want = grid_coord(u, w, g) as f32 + 1.0;
        let c = &map.data[(7 * map.width + cx) as usize * 2..][..2];
        let got = c[0] / c[1];
        assert!((got - want).abs() < 1e-4, "cell {cx}: {got} vs {want}");
        assert!(((c[0] * c[0] + c[1] * c[1]).sqrt() - 1.0).abs() < 1e-5);
    }
    // Image centre -> grid centre; the borders clamp to the edge patches.
    assert!((grid_coord(319.5, 640, g) - 18.0).abs() < 1e-9);
    assert_eq!(grid_coord(0.0, 640, g), 0.0);
    assert_eq!(grid_coord(639.0, 640, g), 36.0);
    // At the model's own size, the pixel at a patch centre lands on that patch.
    assert!((grid_coord(14.0 * 5.0 + 6.5, 518, g) - 5.0).abs() < 1e-9);
}
