//! Weights across the PyTorch divide: a state dict written by `torch.save` lands on the right
//! parameters in the right layouts, safetensors exports load back bit-identically, and bad
//! weight files are refused with one line naming the file and the first offending tensor.

mod common;

use burn::module::Module;
use burn::tensor::{Device, Tensor, TensorData};
use ccl::model::weights::{export_safetensors, import, Format};
use ccl::model::{backbone, Backbone, Network};
use safetensors::tensor::{Dtype, TensorView};
use safetensors::SafeTensors;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

fn flex() -> Device {
    Device::flex()
}

fn fixture() -> PathBuf {
    fixtures().join("pointnetvlad-small.pth")
}

fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/weights")
}

/// The fixture's values, as bench/torch_weights.py writes them: value i of tensor `name`
/// (row-major, PyTorch's layout) is ((7 i + Σ bytes(name)) mod 17 − 8) / 100, and
/// 1 + (i mod 5) / 10 for a BatchNorm running variance.
fn pattern(name: &str, n: usize) -> Vec<f32> {
    if name.ends_with("running_var") {
        return (0..n).map(|i| 1.0 + (i % 5) as f32 / 10.0).collect();
    }
    let h: usize = name.bytes().map(usize::from).sum();
    (0..n)
        .map(|i| (((7 * i + h) % 17) as f32 - 8.0) / 100.0)
        .collect()
}

/// Every tensor of a safetensors file: name → (shape, values).
fn tensors(path: &Path) -> BTreeMap<String, (Vec<usize>, Vec<f32>)> {
    let bytes = std::fs::read(path).unwrap();
    let file = SafeTensors::deserialize(&bytes).unwrap();
    file.tensors()
        .into_iter()
        .map(|(name, view)| {
            assert_eq!(view.dtype(), Dtype::F32, "{name}");
            let values = view
                .data()
                .chunks_exact(4)
                .map(|b| f32::from_le_bytes(b.try_into().unwrap()))
                .collect();
            (name, (view.shape().to_vec(), values))
        })
        .collect()
}

/// Writes `tensors` as a safetensors file without metadata.
fn write(path: &Path, tensors: &BTreeMap<String, (Vec<usize>, Vec<f32>)>) {
    let bytes: Vec<(String, Vec<u8>, Vec<usize>)> = tensors
        .iter()
        .map(|(name, (shape, values))| {
            let data = values.iter().flat_map(|v| v.to_le_bytes()).collect();
            (name.clone(), data, shape.clone())
        })
        .collect();
    let views: Vec<(String, TensorView)> = bytes
        .iter()
        .map(|(name, data, shape)| {
            (
                name.clone(),
                TensorView::new(Dtype::F32, shape.clone(), data).unwrap(),
            )
        })
        .collect();
    safetensors::serialize_to_file(views, None, path).unwrap();
}

/// Descriptors of two fixed clouds.
fn describe(model: &Backbone, points: usize) -> Vec<f32> {
    let values: Vec<f32> = (0..2 * points * 3)
        .map(|i| ((i * 37 % 101) as f32 / 50.0 - 1.0) * 0.9)
        .collect();
    let clouds = Tensor::<3>::from_data(TensorData::new(values, [2, points, 3]), &flex());
    model
        .forward(clouds)
        .into_data()
        .convert::<f32>()
        .try_to_vec::<f32>()
        .unwrap()
}

#[test]
fn a_pytorch_state_dict_lands_on_the_right_parameters_in_the_right_layouts() {
    let model = import(
        &fixture(),
        Format::Pytorch,
        "pointnetvlad-small",
        None,
        &flex(),
    )
    .unwrap();
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("p.safetensors");
    export_safetensors(&model, "pointnetvlad-small", &out).unwrap();
    let exported = tensors(&out);
    assert_eq!(
        exported.len(),
        110,
        "every parameter and BatchNorm statistic"
    );
    for (name, (shape, values)) in &exported {
        assert_eq!(values, &pattern(name, values.len()), "{name} {shape:?}");
    }
    // PyTorch's names and layouts: BatchNorm's weight and bias, a Linear's weight [out, in].
    assert!(exported
        .keys()
        .all(|k| !k.contains("gamma") && !k.contains("beta")));
    assert_eq!(exported["feature_transform.out.weight"].0, [256, 64]);
}

/// jac99/MinkLoc3D's names (MinkowskiEngine layers, `num_batches_tracked` counters) come in
/// through the release's key map: every tensor consumed, each on ccl's parameter of that
/// name, every value (so every kernel offset) in its place.
#[test]
fn a_minkloc3d_release_state_dict_comes_in_through_its_key_map() {
    use ccl::model::weights::release;
    let file = fixtures().join("minkloc3d-small-release.pth");
    let r = release("minkloc3d", "minkloc3d-small").unwrap();
    let model = import(&file, Format::Pytorch, "minkloc3d-small", Some(r), &flex()).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("m.safetensors");
    export_safetensors(&model, "minkloc3d-small", &out).unwrap();
    let exported = tensors(&out);
    assert_eq!(exported.len(), 59);
    for (name, (shape, values)) in &exported {
        assert_eq!(values, &pattern(name, values.len()), "{name} {shape:?}");
    }
    assert_eq!(exported["conv0.weight"].0, [125, 1, 32]);
    // Without the key map the names do not fit; the map is for MinkLoc3D's architecture only.
    let Err(e) = import(&file, Format::Pytorch, "minkloc3d-small", None, &flex()) else {
        panic!("release names accepted as ccl's")
    };
    assert!(e.to_string().contains("needs `blocks.0.bn1.bias`"), "{e}");
    assert!(release("minkloc3d", "logg3d-small").is_err());
    assert!(release("pointnetvlad", "pointnetvlad-small").is_err());
}

/// The fixture's weights give, in ccl, the descriptors a PyTorch implementation of the same
/// PointNetVLAD computes from them (bench/torch_weights.py --describe, committed beside it).
#[test]
fn a_pytorch_state_dict_gives_pytorchs_descriptors() {
    let model = import(
        &fixture(),
        Format::Pytorch,
        "pointnetvlad-small",
        None,
        &flex(),
    )
    .unwrap();
    let text =
        std::fs::read_to_string(fixtures().join("pointnetvlad-small.descriptors.json")).unwrap();
    let torch: serde_json::Value = serde_json::from_str(&text).unwrap();
    let want: Vec<f32> = torch["values"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_f64().unwrap() as f32)
        .collect();
    let got = describe(&model, 1024);
    assert_eq!(got.len(), want.len());
    let worst = common::max_abs_diff(&got, &want);
    let scale = want.iter().fold(0.0f32, |m, v| m.max(v.abs()));
    assert!(
        worst < 1e-4,
        "differs from PyTorch by {worst} (values up to {scale})"
    );
}

#[test]
fn safetensors_exports_load_back_bit_identically() {
    for name in ["pointnetvlad-small", "minkloc3d-small", "logg3d-small"] {
        let entry = backbone(name).unwrap();
        let model = (entry.build)(&flex()).valid();
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("w.safetensors");
        export_safetensors(&model, name, &out).unwrap();
        let back = import(&out, Format::Safetensors, name, None, &flex()).unwrap();
        assert_eq!(back.num_params(), model.num_params(), "{name}");
        assert_eq!(
            describe(&back, entry.points),
            describe(&model, entry.points),
            "{name}"
        );
    }
}

/// The value of the tensor at `path` of `model`'s own parameters, ccl's layout.
fn parameter(model: &Backbone, path: &str) -> (Vec<usize>, Vec<f32>) {
    use burn::store::{bridge, ModuleSnapshot};
    let tensor = model
        .collect(None, None, true)
        .into_iter()
        .find(|t| t.name == path)
        .unwrap_or_else(|| panic!("no parameter {path}"));
    let data = bridge::to_data(&tensor).unwrap();
    (data.shape().to_vec(), data.try_to_vec::<f32>().unwrap())
}

/// A sparse kernel of MinkowskiEngine's layout (offsets x fastest, a 1×1×1 kernel as
/// [C_in, C_out]) lands on ccl's weights offset for offset; the export writes that layout.
#[test]
fn a_known_kernel_offset_lands_on_its_weight() {
    use ccl::ops::sparse::kernel_map::offsets;
    let name = "minkloc3d-small";
    let model = (backbone(name).unwrap().build)(&flex()).valid();
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("m.safetensors");
    export_safetensors(&model, name, &file).unwrap();
    let mut t = tensors(&file);
    assert_eq!(
        t["top.weight"].0,
        [64, 256],
        "a 1×1×1 kernel as [C_in, C_out]"
    );
    // conv0 (5³, 1 → 32): only offset (2, −1, 0) to output 3, at MinkowskiEngine's index
    // x + 5 y + 25 z of the offsets counted from −2.
    let (shape, values) = t.get_mut("conv0.weight").unwrap();
    assert_eq!(shape, &[125, 1, 32]);
    values.iter_mut().for_each(|v| *v = 0.0);
    let (x, y, z): (i32, i32, i32) = (2, -1, 0);
    let engine_index = ((x + 2) + 5 * (y + 2) + 25 * (z + 2)) as usize;
    values[engine_index * 32 + 3] = 0.5;
    // top (1×1×1, 64 → 256): input 7 to output 9.
    let (_, values) = t.get_mut("top.weight").unwrap();
    values.iter_mut().for_each(|v| *v = 0.0);
    values[7 * 256 + 9] = 0.25;
    write(&file, &t);
    let model = import(&file, Format::Safetensors, name, None, &flex()).unwrap();
    let (shape, conv0) = parameter(&model, "conv0.weight");
    assert_eq!(shape, [125, 1, 32]);
    let ours = offsets(5, 1).iter().position(|o| *o == [2, -1, 0]).unwrap();
    assert_ne!(ours, engine_index, "the layouts differ at this offset");
    let nonzero: Vec<usize> = (0..conv0.len()).filter(|&i| conv0[i] != 0.0).collect();
    assert_eq!(nonzero, [ours * 32 + 3]);
    assert_eq!(conv0[ours * 32 + 3], 0.5);
    let (shape, top) = parameter(&model, "top.weight");
    assert_eq!(shape, [1, 64, 256]);
    assert_eq!(top[7 * 256 + 9], 0.25);
}

#[test]
fn bad_weight_files_are_refused_naming_the_file_and_the_first_offending_tensor() {
    let dir = tempfile::tempdir().unwrap();
    let err = |path: &Path, format, name: &str| {
        let Err(e) = import(path, format, name, None, &flex()) else {
            panic!("{} was accepted as {name}", path.display())
        };
        let e = e.to_string();
        assert!(e.starts_with(&path.display().to_string()), "{e}");
        assert_eq!(e.lines().count(), 1, "{e}");
        e
    };
    let text = dir.path().join("notes.pth");
    std::fs::write(&text, "not weights").unwrap();
    assert!(err(&text, Format::Pytorch, "minkloc3d-small").contains("not a readable weights file"));
    assert!(err(&text, Format::Safetensors, "minkloc3d-small").contains("not a safetensors file"));

    let mink = dir.path().join("mink.safetensors");
    let model = (backbone("minkloc3d-small").unwrap().build)(&flex());
    export_safetensors(&model, "minkloc3d-small", &mink).unwrap();
    assert!(err(&mink, Format::Safetensors, "pointnetvlad-small")
        .contains("holds backbone `minkloc3d-small`'s weights, not `pointnetvlad-small`'s"));

    // Without the metadata, another network's weights fail on their names.
    let all = tensors(&mink);
    let plain = dir.path().join("plain.safetensors");
    write(&plain, &all);
    assert!(err(&plain, Format::Safetensors, "pointnetvlad-small").contains("needs `"));

    let mut missing = all.clone();
    missing.remove("blocks.0.conv1.weight");
    write(&plain, &missing);
    let e = err(&plain, Format::Safetensors, "minkloc3d-small");
    assert!(e.contains("needs `blocks.0.conv1.weight`"), "{e}");

    let mut reshaped = all.clone();
    reshaped.insert("bn0.weight".into(), (vec![16], vec![1.0; 16]));
    write(&plain, &reshaped);
    let e = err(&plain, Format::Safetensors, "minkloc3d-small");
    assert!(
        e.contains("bn0") && e.contains("expected") && e.contains("found"),
        "{e}"
    );

    let mut extra = all;
    extra.insert("head.weight".into(), (vec![2, 2], vec![0.0; 4]));
    write(&plain, &extra);
    let e = err(&plain, Format::Safetensors, "minkloc3d-small");
    assert!(e.contains("`head.weight` has no place"), "{e}");
}

#[test]
fn import_and_export_round_trip_on_the_command_line() {
    let dir = tempfile::tempdir().unwrap();
    let ckpt = dir.path().join("p.bpk");
    let import = |format: &str, file: &Path, backbone: &str, out: &Path| {
        let (file, out) = (file.to_str().unwrap(), out.to_str().unwrap());
        common::ccl(&["import", format, file, "--backbone", backbone, "--out", out])
    };
    let (code, stdout, stderr) = import("pytorch", &fixture(), "pointnetvlad-small", &ckpt);
    assert_eq!(code, 0, "{stderr}");
    assert!(stdout.contains("1257177 parameters"), "{stdout}");
    let out = dir.path().join("p.safetensors");
    let (code, _, stderr) = common::ccl(&[
        "export",
        "safetensors",
        ckpt.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert_eq!(code, 0, "{stderr}");
    let exported = tensors(&out);
    assert!(exported
        .iter()
        .all(|(name, (_, values))| values == &pattern(name, values.len())));

    // The wrong backbone: one line, non-zero, nothing written.
    let wrong = dir.path().join("wrong.bpk");
    let (code, _, stderr) = import("safetensors", &out, "minkloc3d-small", &wrong);
    assert_ne!(code, 0);
    assert!(
        stderr.contains("holds backbone `pointnetvlad-small`'s weights"),
        "{stderr}"
    );
    assert!(!wrong.exists());
    let (code, _, stderr) = import("safetensors", &out, "pointnetvlad-small", &out);
    assert_ne!(code, 0);
    assert!(stderr.contains("would overwrite the file read"), "{stderr}");
}
