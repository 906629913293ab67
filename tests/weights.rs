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

/// The fixture's state dict in ccl's pointnetvlad-small.
fn fixture_model() -> Backbone {
    import(
        &fixture(),
        Format::Pytorch,
        "pointnetvlad-small",
        None,
        &flex(),
    )
    .unwrap()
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
    let model = fixture_model();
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
    let model = fixture_model();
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

/// The name CCL's LoGG3D-Net (SPVCNN's torchsparse modules under `spvcnn.`) gives a tensor
/// of ccl's logg3d, written out from SPVCNN's definition.
fn spvcnn_name(ours: &str) -> String {
    let p: Vec<&str> = ours.split('.').collect();
    let tail = |from: usize| p[from..].join(".");
    let index = |i: usize| p[i].parse::<usize>().unwrap();
    let block = |from: usize| match p[from] {
        "conv1" => "net.0.kernel".to_string(),
        "bn1" => format!("net.1.{}", tail(from + 1)),
        "conv2" => "net.3.kernel".to_string(),
        "bn2" => format!("net.4.{}", tail(from + 1)),
        "shortcut" if p[from + 1] == "0" => "downsample.0.kernel".to_string(),
        "shortcut" => format!("downsample.1.{}", tail(from + 2)),
        other => panic!("{other} in {ours}"),
    };
    let name = match p[0] {
        "stem" if p[2] == "conv" => format!("stem.{}.kernel", 3 * index(1)),
        "stem" => format!("stem.{}.{}", 3 * index(1) + 1, tail(3)),
        "down" | "up" => {
            let stage = match p[0] {
                "down" => format!("stage{}", index(1) + 1),
                _ => format!("up{}", index(1) + 1),
            };
            match (p[0], p[2], p[3]) {
                (_, "entry", "bn") => format!("{stage}.0.net.1.{}", tail(4)),
                (_, "entry", _) => format!("{stage}.0.net.0.kernel"),
                ("down", _, b) => {
                    format!("{stage}.{}.{}", b.parse::<usize>().unwrap() + 1, block(4))
                }
                (_, _, b) => format!("{stage}.1.{b}.{}", block(4)),
            }
        }
        "head" => format!("classifier.0.{}", tail(1)),
        other => panic!("{other} in {ours}"),
    };
    format!("spvcnn.{name}")
}

/// CCL's LoGG3D-Net state dict comes in through the `logg3d` release's key map, every tensor
/// consumed, with torchsparse's kernel layout: odd kernels x fastest, even ones z fastest,
/// 1×1×1 kernels [C_in, C_out]. SPVCNN's point branches are refused by name.
#[test]
fn a_logg3d_release_state_dict_comes_in_through_its_key_map_and_layout() {
    use ccl::model::weights::release;
    let name = "logg3d-small";
    let model = (backbone(name).unwrap().build)(&flex()).valid();
    let dir = tempfile::tempdir().unwrap();
    let ours = dir.path().join("ours.safetensors");
    export_safetensors(&model, name, &ours).unwrap();
    let mut t: BTreeMap<_, _> = tensors(&ours)
        .into_iter()
        .map(|(k, v)| (spvcnn_name(&k), v))
        .collect();
    // stage1's 2³ stride-2 convolution: offset (1, 0, 0) at torchsparse's index x·4 + y·2 + z
    // (ccl's too); stage1's first 3³ convolution: offset (1, 0, −1) at (x+1) + 3 (y+1) + 9 (z+1).
    for (key, index) in [
        ("spvcnn.stage1.0.net.0.kernel", 4),
        ("spvcnn.stage1.1.net.0.kernel", 2 + 3),
    ] {
        let (shape, values) = t.get_mut(key).unwrap();
        let row = shape[1] * shape[2];
        values.iter_mut().for_each(|v| *v = 0.0);
        values[index * row] = 0.5;
    }
    assert_eq!(t["spvcnn.stage2.1.downsample.0.kernel"].0, [20, 40]);
    let file = dir.path().join("release.safetensors");
    write(&file, &t);
    let r = release("logg3d", name).unwrap();
    let back = import(&file, Format::Safetensors, name, Some(r), &flex()).unwrap();
    let position = |k: usize, o: [i32; 3]| {
        ccl::ops::sparse::kernel_map::offsets(k, 1)
            .iter()
            .position(|x| *x == o)
            .unwrap()
    };
    for (path, k, offset) in [
        ("down.0.entry.conv.weight", 2, [1, 0, 0]),
        ("down.0.blocks.0.conv1.weight", 3, [1, 0, -1]),
    ] {
        let (shape, values) = parameter(&back, path);
        let row = shape[1] * shape[2];
        let nonzero: Vec<usize> = (0..values.len()).filter(|&i| values[i] != 0.0).collect();
        assert_eq!(nonzero, [position(k, offset) * row], "{path}");
    }
    assert_eq!(
        position(3, [1, 0, -1]),
        21,
        "where ccl keeps what torchsparse keeps at 5"
    );
    // SPVCNN's point branches have no place in ccl's network.
    t.insert(
        "spvcnn.point_transforms.0.0.weight".into(),
        (vec![163, 20], vec![0.0; 163 * 20]),
    );
    write(&file, &t);
    let Err(e) = import(&file, Format::Safetensors, name, Some(r), &flex()) else {
        panic!("point branches accepted")
    };
    assert!(
        e.to_string().contains("spvcnn.point_transforms.0.0.weight"),
        "{e}"
    );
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
