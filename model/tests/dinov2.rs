//! Depth-Anything-V2's encoder weights in: a DINOv2 ViT built in PyTorch
//! with random weights under Depth-Anything-V2's key names
//! (`scripts/dinov2_fixture.py model/tests/data/dinov2-tiny`, 28 × 28, patch 14,
//! D 24, 2 blocks) loads from its `.pth` (burn-store's PytorchStore) and its
//! safetensors conversion, and our encoder reproduces PyTorch's features on
//! the fixture's inputs within 1e-4, at 28 × 28 and, its position
//! embeddings resampled as DINOv2 does, at 42 and 56. Files that do not fit
//! are refused by name.

#![allow(clippy::unwrap_used)] // tests unwrap: a failure is the test failing

use std::path::{Path, PathBuf};

use navthinker_model::PatchEncoderConfig;
use navthinker_model::burn::tensor::{Device, Tensor, TensorData};

fn data(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data").join(name)
}

fn floats(v: &serde_json::Value) -> Vec<f32> {
    v.as_array().unwrap().iter().map(|x| x.as_f64().unwrap() as f32).collect()
}

fn dims<const D: usize>(v: &serde_json::Value) -> [usize; D] {
    let d: Vec<usize> =
        v.as_array().unwrap().iter().map(|x| x.as_u64().unwrap() as usize).collect();
    d.try_into().unwrap()
}

fn tiny() -> PatchEncoderConfig {
    PatchEncoderConfig::depth_anything_v2_vits()
        .with_image_size(28)
        .with_d_model(24)
        .with_layers(2)
        .with_heads(2)
}

#[test]
fn dinov2_weights_load_from_pth_and_safetensors_and_match_pytorch() {
    let fx: serde_json::Value =
        serde_json::from_slice(&std::fs::read(data("dinov2-tiny.json")).unwrap()).unwrap();
    let dev = Device::flex();
    let input = Tensor::<4>::from_data(
        TensorData::new(floats(&fx["input"]), dims::<4>(&fx["input_shape"])),
        &dev,
    );
    let want = floats(&fx["features"]);
    let diff = |enc: &navthinker_model::PatchEncoder| -> f32 {
        let got: Vec<f32> =
            enc.forward(input.clone()).into_data().convert::<f32>().try_into_vec::<f32>().unwrap();
        assert_eq!(got.len(), want.len());
        got.iter().zip(&want).map(|(a, b)| (a - b).abs()).fold(0.0, f32::max)
    };
    for file in ["dinov2-tiny.pth", "dinov2-tiny.safetensors"] {
        let (enc, report) =
            tiny().init(&dev).load_dinov2(&data(file)).unwrap_or_else(|e| panic!("{e}"));
        // Patch conv (2), class token, positions, per block 14 (two norms, qkv, proj, fc1, fc2: 2 each; two LayerScales), final norm (2).
        assert_eq!(report.applied, 2 + 1 + 1 + 2 * 14 + 2, "{file}");
        let mut unused = report.unused.clone();
        unused.sort();
        assert_eq!(unused, ["depth_head.bias", "depth_head.weight", "mask_token"], "{file}");
        let d = diff(&enc);
        eprintln!("{file}: max |ours - pytorch| = {d:.3e}");
        assert!(d <= 1e-4, "{file}: max |ours - pytorch| = {d}");
    }
    // The check can fail: a fresh encoder's features are far off.
    assert!(diff(&tiny().init(&dev)) > 1e-2);
    // Other input sizes: the 2 x 2 grid of position embeddings resampled to 3 x 3 and 4 x 4 as DINOv2 does.
    for r in fx["resized"].as_array().unwrap() {
        let s = r["image"].as_u64().unwrap() as usize;
        let input = Tensor::<4>::from_data(
            TensorData::new(floats(&r["input"]), dims::<4>(&r["input_shape"])),
            &dev,
        );
        let want = floats(&r["features"]);
        for file in ["dinov2-tiny.pth", "dinov2-tiny.safetensors"] {
            let (enc, report) = tiny()
                .with_image_size(s)
                .init(&dev)
                .load_dinov2(&data(file))
                .unwrap_or_else(|e| panic!("{e}"));
            assert_eq!(
                (report.resampled_from, report.applied),
                (Some(2), 2 + 1 + 1 + 2 * 14 + 2),
                "{file} at {s}"
            );
            let got: Vec<f32> = enc
                .forward(input.clone())
                .into_data()
                .convert::<f32>()
                .try_into_vec::<f32>()
                .unwrap();
            assert_eq!(got.len(), want.len());
            let d = got.iter().zip(&want).map(|(a, b)| (a - b).abs()).fold(0.0, f32::max);
            eprintln!("{file} at {s} x {s}: max |ours - pytorch| = {d:.3e}");
            assert!(d <= 1e-4, "{file} at {s}: max |ours - pytorch| = {d}");
        }
    }
    // The same size loads as it is.
    assert_eq!(
        tiny().init(&dev).load_dinov2(&data("dinov2-tiny.pth")).unwrap().1.resampled_from,
        None
    );
    // A file of another size, named; a file that is not a state dict; another extension.
    let e = tiny()
        .with_d_model(32)
        .with_heads(2)
        .init(&dev)
        .load_dinov2(&data("dinov2-tiny.pth"))
        .unwrap_err()
        .to_string();
    assert!(e.contains("dinov2-tiny.pth") && e.contains("do not fit"), "{e}");
    let e = tiny().init(&dev).load_dinov2(&data("dinov2-tiny.json")).unwrap_err().to_string();
    assert!(e.contains("expected a PyTorch state dict"), "{e}");
    let junk = std::env::temp_dir().join(format!("navthinker-junk-{}.pth", std::process::id()));
    std::fs::write(&junk, b"not a pickle").unwrap();
    let e = tiny().init(&dev).load_dinov2(&junk).unwrap_err().to_string();
    let _ = std::fs::remove_file(&junk);
    assert!(e.contains("navthinker-junk"), "{e}");
    let e = tiny().init(&dev).load_dinov2(Path::new("no/such/file.pth")).unwrap_err();
    assert_eq!(
        (e.path.as_path(), e.message.as_str()),
        (Path::new("no/such/file.pth"), "no such file")
    );
}

/// The full size, once, where a fixture of it exists
/// (`python scripts/dinov2_fixture.py DIR/vits --full`, then
/// `NAVTHINKER_DINOV2_FULL=DIR/vits cargo test --release -p navthinker-model --test dinov2 -- --ignored`).
#[test]
#[ignore = "needs a full-size fixture: see the doc comment"]
fn full_size_vits_matches_pytorch() {
    let prefix = std::env::var("NAVTHINKER_DINOV2_FULL")
        .expect("NAVTHINKER_DINOV2_FULL=path prefix of the full fixture");
    let fx: serde_json::Value =
        serde_json::from_slice(&std::fs::read(format!("{prefix}.json")).unwrap()).unwrap();
    let dev = Device::flex();
    let input = Tensor::<4>::from_data(
        TensorData::new(floats(&fx["input"]), dims::<4>(&fx["input_shape"])),
        &dev,
    );
    let want = floats(&fx["features"]);
    for ext in ["pth", "safetensors"] {
        let t0 = std::time::Instant::now();
        let (enc, report) = PatchEncoderConfig::depth_anything_v2_vits()
            .init(&dev)
            .load_dinov2(Path::new(&format!("{prefix}.{ext}")))
            .unwrap_or_else(|e| panic!("{e}"));
        let load = t0.elapsed();
        let t1 = std::time::Instant::now();
        let got: Vec<f32> =
            enc.forward(input.clone()).into_data().convert::<f32>().try_into_vec::<f32>().unwrap();
        let d = got.iter().zip(&want).map(|(a, b)| (a - b).abs()).fold(0.0, f32::max);
        eprintln!(
            "{ext}: {} tensors applied, load {:.2} s, forward of {} images {:.2} s, max |ours - pytorch| = {d:.3e}",
            report.applied,
            load.as_secs_f64(),
            fx["input_shape"][0],
            t1.elapsed().as_secs_f64()
        );
        assert!(d <= 1e-4, "{ext}: {d}");
        // The paper's other input size: the 37 x 37 grid resampled.
        for r in fx["resized"].as_array().into_iter().flatten() {
            let s = r["image"].as_u64().unwrap() as usize;
            let input = Tensor::<4>::from_data(
                TensorData::new(floats(&r["input"]), dims::<4>(&r["input_shape"])),
                &dev,
            );
            let want = floats(&r["features"]);
            let (enc, report) = PatchEncoderConfig::depth_anything_v2_vits()
                .with_image_size(s)
                .init(&dev)
                .load_dinov2(Path::new(&format!("{prefix}.{ext}")))
                .unwrap_or_else(|e| panic!("{e}"));
            assert_eq!(report.resampled_from, Some(37));
            let got: Vec<f32> =
                enc.forward(input).into_data().convert::<f32>().try_into_vec::<f32>().unwrap();
            let d = got.iter().zip(&want).map(|(a, b)| (a - b).abs()).fold(0.0, f32::max);
            eprintln!("{ext} at {s} x {s}: max |ours - pytorch| = {d:.3e}");
            assert!(d <= 1e-4, "{ext} at {s}: {d}");
        }
    }
}
