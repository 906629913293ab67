//! The parts of the continual learner: the losses against the reference vectors, the momentum
//! update, the frozen teacher, negative sampling from the feature pool.

mod common;

use burn::module::{Module, ModuleVisitor, Param, ParamId};
use burn::tensor::{Device, Tensor, TensorData};
use ccl::backend::BackendKind;
use ccl::data::tuples::Tuples;
use ccl::learn::config::{Diagonal, Negatives, TrainingConfig};
use ccl::learn::contrastive::info_nce;
use ccl::learn::dataset::TrainingSet;
use ccl::learn::distill::{distribution_kd, structure_aware_kd};
use ccl::learn::learner::{init_backbone, ContinualLearner};
use ccl::learn::momentum::momentum_update;
use ccl::learn::pool::draw_negatives;
use ccl::learn::strategy::method;
use ccl::learn::triplet::mask_tensor;
use ccl::model::backbone;
use ccl::model::encoder::Encoder;
use common::{backends, matrix, toy_scans, vector_case};
use proptest::prelude::*;
use rand::{Rng, SeedableRng};
use std::collections::HashMap;

fn flex() -> Device {
    BackendKind::Flex.device().unwrap()
}

fn tensor2(rows: &[Vec<f64>], device: &Device) -> Tensor<2> {
    let d = rows[0].len();
    let flat: Vec<f32> = rows.iter().flatten().map(|&v| v as f32).collect();
    Tensor::from_data(TensorData::new(flat, [rows.len(), d]), device)
}

fn scalar(t: Tensor<1>) -> f64 {
    t.into_scalar::<f32>() as f64
}

fn close(got: f64, want: f64) {
    assert!(
        (got - want).abs() <= 1e-4 * want.abs().max(1e-3),
        "got {got}, want {want}"
    );
}

#[test]
fn contrastive_loss_with_sampled_negatives_matches_reference() {
    let case = vector_case("contrastive_sampled");
    let i = &case["inputs"];
    let device = flex();
    let negatives: Vec<Vec<Vec<f64>>> = i["negatives"]
        .as_array()
        .unwrap()
        .iter()
        .map(matrix)
        .collect();
    let (b, k) = (negatives.len(), negatives[0].len());
    // Every query's own negatives, stacked as one pool; each query draws its own block.
    let pool: Vec<Vec<f64>> = negatives.iter().flatten().cloned().collect();
    let drawn: Vec<bool> = (0..b * b * k)
        .map(|x| (x % (b * k)) / k == x / (b * k))
        .collect();
    let loss = info_nce(
        tensor2(&matrix(&i["q"]), &device),
        tensor2(&matrix(&i["k_pos"]), &device),
        tensor2(&pool, &device),
        mask_tensor(&drawn, [b, b * k], &device),
        i["tau"].as_f64().unwrap() as f32,
    );
    close(scalar(loss), case["expected"]["loss"].as_f64().unwrap());
}

#[test]
fn contrastive_loss_over_a_masked_pool_matches_reference() {
    let case = vector_case("contrastive_pool_masked");
    let i = &case["inputs"];
    let device = flex();
    let non_negative: Vec<bool> = i["non_negative"]
        .as_array()
        .unwrap()
        .iter()
        .flat_map(|r| r.as_array().unwrap().iter().map(|v| v.as_bool().unwrap()))
        .collect();
    let pool = matrix(&i["pool"]);
    let b = non_negative.len() / pool.len();
    let drawn: Vec<bool> = non_negative.iter().map(|n| !n).collect();
    let loss = info_nce(
        tensor2(&matrix(&i["q"]), &device),
        tensor2(&matrix(&i["k_pos"]), &device),
        tensor2(&pool, &device),
        mask_tensor(&drawn, [b, pool.len()], &device),
        i["tau"].as_f64().unwrap() as f32,
    );
    close(scalar(loss), case["expected"]["loss"].as_f64().unwrap());
}

#[test]
fn distribution_kd_matches_reference_in_both_conventions() {
    let case = vector_case("distribution_kd");
    let i = &case["inputs"];
    let device = flex();
    let tau = i["tau"].as_f64().unwrap() as f32;
    for (diagonal, key) in [
        (Diagonal::Exclude, "loss_exclude_diagonal"),
        (Diagonal::Zero, "loss_zero_diagonal"),
    ] {
        let loss = distribution_kd(
            tensor2(&matrix(&i["z_student"]), &device),
            tensor2(&matrix(&i["z_teacher"]), &device),
            tau,
            diagonal,
        );
        close(scalar(loss), case["expected"][key].as_f64().unwrap());
    }
}

#[test]
fn structure_aware_kd_matches_reference() {
    let case = vector_case("structure_aware_kd");
    let i = &case["inputs"];
    let device = flex();
    let loss = structure_aware_kd(
        tensor2(&matrix(&i["e_new"]), &device),
        tensor2(&matrix(&i["e_old"]), &device),
        i["margin"].as_f64().unwrap() as f32,
    );
    close(scalar(loss), case["expected"]["loss"].as_f64().unwrap());
}

#[test]
fn kd_losses_vanish_when_student_equals_teacher_and_have_gradients() {
    let device = flex().autodiff();
    let mut r = rand_chacha::ChaCha8Rng::seed_from_u64(1);
    let rows: Vec<Vec<f64>> = (0..6)
        .map(|_| (0..8).map(|_| r.gen_range(-1.0..1.0)).collect())
        .collect();
    let z = tensor2(&rows, &device).require_grad();
    let same = tensor2(&rows, &device.clone().without_autodiff());
    assert!(
        scalar(distribution_kd(
            z.clone(),
            same.clone(),
            0.1,
            Diagonal::Exclude
        ))
        .abs()
            < 1e-5
    );
    assert!(scalar(structure_aware_kd(z.clone(), same, 0.0002)).abs() < 1e-7);
    // Against a different teacher the gradient is finite everywhere (zero-length differences
    // of the diagonal included).
    let other: Vec<Vec<f64>> = rows
        .iter()
        .map(|r| r.iter().map(|v| v * 0.5 + 0.1).collect())
        .collect();
    let teacher = tensor2(&other, &device.clone().without_autodiff());
    let loss = structure_aware_kd(z.clone(), teacher.clone(), 0.0002)
        + distribution_kd(z.clone(), teacher, 0.1, Diagonal::Exclude);
    let grads = loss.backward();
    let g: Vec<f32> = z
        .grad(&grads)
        .unwrap()
        .into_data()
        .convert::<f32>()
        .try_into_vec()
        .unwrap();
    assert!(g.iter().all(|v| v.is_finite()) && g.iter().any(|v| *v != 0.0));
}

/// Every float tensor of a module, by id.
#[derive(Default)]
struct Values(HashMap<ParamId, Vec<f32>>);

impl ModuleVisitor for Values {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        let v = param
            .val()
            .into_data()
            .convert::<f32>()
            .try_into_vec()
            .unwrap();
        self.0.insert(param.id, v);
    }
}

fn values<M: Module>(m: &M) -> HashMap<ParamId, Vec<f32>> {
    let mut v = Values::default();
    m.visit(&mut v);
    v.0
}

/// `places` places, each scanned twice 2 m apart, 500 m from the next.
fn toy_set(places: usize) -> TrainingSet {
    let set = toy_scans(places, 500.0, 512, 1.0, places as u64);
    let tuples = Tuples::build(&set.positions(), 10.0, 50.0);
    TrainingSet::single("toy", &set, &tuples)
}

fn encoder(device: &Device, seed: u64) -> Encoder {
    let b = init_backbone(backbone("pointnetvlad-small").unwrap(), device, seed);
    Encoder::new(b, true, device)
}

fn config(extra: &str) -> TrainingConfig {
    toml::from_str(&format!(
        "epochs = 1\npairs_per_batch = 4\naugment = false\n[optimizer]\nkind = \"adam\"\nlearning_rate = 0.01\n{extra}"
    ))
    .unwrap()
}

#[test]
fn momentum_update_is_exact_and_leaves_the_query_alone() {
    let device = flex();
    // Query and key share their ids but not their values: the key is the query's copy, moved
    // by a training step.
    let initial = encoder(&device.clone().autodiff(), 1);
    let query = initial.valid();
    let mut learner = ContinualLearner::new(
        initial,
        method("ccl").unwrap(),
        config("[contrastive]\nnegatives = 8\ncontinual_negatives = 8"),
        256,
        &device.clone().autodiff(),
    );
    learner.train_step(&toy_set(8), 0, 1, false).unwrap();
    let key = learner.student.valid();
    let (q0, k0) = (values(&query), values(&key));
    assert_eq!(q0.len(), k0.len());
    assert!(
        q0.iter().any(|(id, v)| &k0[id] != v),
        "the key must differ to test anything"
    );
    let m = 0.9;
    let key = momentum_update(key, &query, m);
    let k1 = values(&key);
    assert_eq!(values(&query), q0, "the query encoder was modified");
    for (id, q) in &q0 {
        for ((a, b), got) in k0[id].iter().zip(q).zip(&k1[id]) {
            let want = a * m as f32 + b * (1.0 - m) as f32;
            assert!(
                (got - want).abs() <= 1e-6 * want.abs().max(1.0),
                "{got} vs {want}"
            );
        }
    }
}

#[test]
fn the_teacher_is_frozen_and_receives_no_gradient() {
    let train = flex().autodiff();
    let mut learner = ContinualLearner::new(
        encoder(&train, 2),
        method("ccl").unwrap(),
        config("[contrastive]\nnegatives = 8\ncontinual_negatives = 8"),
        256,
        &train,
    );
    // A continual step with a memory: the second half of the set plays the memory.
    let mut set = toy_set(12);
    set.current = 16;
    set.memory_pairs = (8..12).map(|p| [2 * p, 2 * p + 1]).collect();
    let mut state = learner.begin(&set, 1, 3);
    let teacher = state
        .teacher
        .as_ref()
        .expect("step 2 with distillation has a teacher");
    let before = values(teacher);
    let student_before = values(&learner.student.valid());
    let log = learner.train_with(&mut state, &set, 1, 3, false).unwrap();
    assert_eq!(
        log.distillation.len(),
        log.losses.len(),
        "every batch distilled"
    );
    let teacher = state.teacher.as_ref().unwrap();
    assert_eq!(
        values(teacher),
        before,
        "the teacher changed during the step"
    );
    assert_ne!(
        values(&learner.student.valid()),
        student_before,
        "the student did not train"
    );
    struct NoGrad(usize);
    impl ModuleVisitor for NoGrad {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            let t = param.val();
            assert!(!t.is_require_grad() && !t.device().is_autodiff());
            self.0 += 1;
        }
    }
    let mut check = NoGrad(0);
    teacher.visit(&mut check);
    assert!(check.0 > 0);
}

#[test]
fn every_method_trains_a_continual_step() {
    for &(name, _) in ccl::learn::strategy::METHODS {
        let train = flex().autodiff();
        let strategy = method(name).unwrap();
        let mut learner = ContinualLearner::new(
            Encoder::new(
                init_backbone(backbone("pointnetvlad-small").unwrap(), &train, 4),
                strategy.projector,
                &train,
            ),
            strategy,
            config("[contrastive]\nnegatives = 8\ncontinual_negatives = \"all\""),
            256,
            &train,
        );
        let mut set = toy_set(12);
        set.current = 16;
        set.memory_pairs = (8..12).map(|p| [2 * p, 2 * p + 1]).collect();
        let log = learner.train_step(&set, 1, 5, false).unwrap();
        assert!(
            !log.losses.is_empty() && log.losses.iter().all(|l| l.is_finite()),
            "{name}"
        );
        assert_eq!(
            log.distillation.is_empty(),
            name == "fine-tuning",
            "{name}: distillation terms {:?}",
            log.distillation
        );
    }
}

/// Every float tensor of a module, in the order the module visits them (two modules built
/// alike share no ids).
fn ordered_values<M: Module>(m: &M) -> Vec<Vec<f32>> {
    #[derive(Default)]
    struct Ordered(Vec<Vec<f32>>);
    impl ModuleVisitor for Ordered {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            let v = param.val().into_data().convert::<f32>();
            self.0.push(v.try_into_vec().unwrap());
        }
    }
    let mut v = Ordered::default();
    m.visit(&mut v);
    v.0
}

/// The runner lets cells share their first step when strategy and settings agree on what a
/// first step reads (`Strategy::first_step`, `TrainingConfig::first_step`). Strategies and
/// settings that differ only elsewhere train the same first step, to the last bit; a change
/// to what a first step reads changes it.
#[test]
fn a_first_step_reads_only_what_its_fingerprint_keeps() {
    use ccl::learn::config::{AllRows, KdWeighting};
    use ccl::learn::strategy::{Distillation, Memory, Strategy};
    let set = toy_set(8);
    let train = |strategy: Strategy, config: &TrainingConfig| {
        let device = flex().autodiff();
        let b = init_backbone(backbone("pointnetvlad-small").unwrap(), &device, 3);
        let student = Encoder::new(b, strategy.projector, &device);
        let mut learner = ContinualLearner::new(student, strategy, config.clone(), 256, &device);
        let log = learner.train_step(&set, 0, 7, false).unwrap();
        (log.losses, ordered_values(&learner.student.valid()))
    };
    let base = config("[contrastive]\nnegatives = 8\ncontinual_negatives = 8");
    // Every setting that acts from the second step on, changed.
    let mut later = base.clone();
    later.continual_epochs = Some(3);
    later.optimizer.continual_learning_rate = Some(0.5);
    later.contrastive.continual_negatives = Negatives::Every(AllRows::All);
    later.memory.pairs = 2;
    later.memory.pairs_per_batch = Some(1);
    later.memory.selection = "greedy".into();
    later.distillation.temperature = 0.5;
    later.distillation.weighting = KdWeighting::Sigmoid;
    later.distillation.structure_weight = 1.0;
    later.prompt.epochs = Some(5);
    // And the other objective's settings.
    let mut triplet_later = later.clone();
    triplet_later.contrastive.negatives = Negatives::Count(12);
    triplet_later.contrastive.temperature = 0.5;
    let mut contrastive_later = later;
    contrastive_later.margin = 0.7;
    contrastive_later.swap = true;
    let fine_tuning = method("fine-tuning").unwrap();
    let ccl = method("ccl").unwrap();
    let contrastive_alone = Strategy {
        memory: Memory::None,
        distillation: Distillation::None,
        ..ccl
    };
    for (a, b, later) in [
        (fine_tuning, method("lifelongpr").unwrap(), &triplet_later),
        (fine_tuning, method("incloud").unwrap(), &triplet_later),
        (contrastive_alone, ccl, &contrastive_later),
    ] {
        assert_eq!(a.first_step(), b.first_step());
        assert_eq!(base.first_step(a.objective), later.first_step(b.objective));
        assert_eq!(train(a, &base), train(b, later), "{a:?} against {b:?}");
    }
    // What a first step reads moves it.
    let mut margin = base.clone();
    margin.margin = 0.7;
    let mut negatives = base.clone();
    negatives.contrastive.negatives = Negatives::Count(12);
    for (s, changed) in [(fine_tuning, &margin), (ccl, &negatives)] {
        assert_ne!(
            base.first_step(s.objective),
            changed.first_step(s.objective)
        );
        assert_ne!(train(s, &base).0, train(s, changed).0, "{s:?}");
    }
}

/// LifelongPR's prompt: absent in the first step; from the second on, the prompt-only stage
/// leaves the backbone as it was, the two-stage schedule trains both (the prompt only in its
/// own stage), one stage trains both together.
#[test]
fn prompt_stages_train_only_what_they_name() {
    use ccl::learn::strategy::Prompting;
    let set = toy_set(12);
    let run = |prompting: Prompting, extra: &str| {
        let train = flex().autodiff();
        let mut strategy = method("incloud").unwrap();
        strategy.prompt = prompting;
        let mut learner = ContinualLearner::new(
            encoder_without_head(&train, 6),
            strategy,
            config(extra),
            256,
            &train,
        );
        learner.train_step(&set, 0, 5, false).unwrap();
        assert!(
            learner.student.prompt.is_none(),
            "a prompt in the first step"
        );
        let backbone_before = values(&learner.student.backbone.valid());
        let log = learner.train_step(&set, 1, 5, false).unwrap();
        let prompt = learner
            .student
            .prompt
            .as_ref()
            .expect("a prompt from step 2");
        (
            values(&learner.student.backbone.valid()) != backbone_before,
            values(&prompt.valid()),
            log,
        )
    };
    let (backbone_moved, _, only) = run(Prompting::PromptOnly, "");
    assert!(!backbone_moved, "the prompt-only stage moved the backbone");
    let (backbone_moved, _, two) = run(
        Prompting::TwoStage,
        "[prompt]\nepochs = 2\nlearning_rate_factor = 0.1",
    );
    assert!(backbone_moved);
    // Two stages: the prompt's two epochs, then the backbone's one.
    assert_eq!(two.losses.len(), 3 * only.losses.len());
    let (backbone_moved, _, one) = run(Prompting::OneStage, "");
    assert!(backbone_moved);
    assert_eq!(one.losses.len(), only.losses.len());
    // A fresh prompt trained by its stage differs from the same prompt untrained.
    let (_, trained, _) = run(Prompting::PromptOnly, "");
    let (_, untrained, _) = run(
        Prompting::PromptOnly,
        "[prompt]\nlearning_rate_factor = 1e-30",
    );
    assert_ne!(
        trained, untrained,
        "the prompt stage did not train the prompt"
    );
}

fn encoder_without_head(device: &Device, seed: u64) -> Encoder {
    let b = init_backbone(backbone("pointnetvlad-small").unwrap(), device, seed);
    Encoder::new(b, false, device)
}

fn random_tuples(positions: &[[f64; 2]]) -> Tuples {
    Tuples::build(positions, 10.0, 50.0)
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(48))]

    #[test]
    fn no_non_negative_is_ever_drawn(
        points in proptest::collection::vec((0.0f64..300.0, 0.0f64..300.0), 2..120),
        k in 1usize..200,
        seed in any::<u64>(),
    ) {
        let positions: Vec<[f64; 2]> = points.iter().map(|&(x, y)| [x, y]).collect();
        let tuples = random_tuples(&positions);
        let n = positions.len();
        let queries: Vec<usize> = (0..n).step_by(3).collect();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        for negatives in [Negatives::Count(k), serde_json::from_str::<Negatives>("\"all\"").unwrap()] {
            let drawn = draw_negatives(&tuples, n, &queries, negatives, &mut rng);
            for (b, &q) in queries.iter().enumerate() {
                let row = &drawn[b * n..(b + 1) * n];
                let available = (0..n).filter(|&r| tuples.is_negative(q, r)).count();
                prop_assert_eq!(row.iter().filter(|&&d| d).count(), negatives.take(available));
                for (r, &d) in row.iter().enumerate() {
                    prop_assert!(!d || tuples.is_negative(q, r), "query {} drew its non-negative {}", q, r);
                }
            }
        }
    }
}

/// One batch of four current pairs beside four memory pairs, in a continual step, from the
/// same initial weights (`reference`) on every backend: (backend, the step's losses, its KD
/// terms), batch by batch.
fn step_on_every_backend(
    variant: &str,
    reference: &Encoder,
    config: TrainingConfig,
) -> Vec<(BackendKind, Vec<f64>, Vec<f64>)> {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("ref.bpk");
    let head_path = dir.path().join("head.bpk");
    ccl::model::checkpoint::save(&reference.backbone, "pointnetvlad-small", &path).unwrap();
    if let Some(head) = &reference.head {
        ccl::model::checkpoint::save_module(head, &head_path).unwrap();
    }
    if let Some(prompt) = &reference.prompt {
        ccl::model::checkpoint::save_module(prompt, &ccl::model::checkpoint::prompt_path(&path))
            .unwrap();
    }
    let mut set = toy_set(8);
    set.current = 8;
    set.memory_pairs = (4..8).map(|p| [2 * p, 2 * p + 1]).collect();
    backends()
        .into_iter()
        .map(|kind| {
            let train = kind.device().unwrap().autodiff();
            let backbone =
                ccl::model::checkpoint::load(&path, "pointnetvlad-small", &train).unwrap();
            let head = reference.head.as_ref().map(|_| {
                ccl::model::checkpoint::load_module(
                    ccl::model::head::ProjectionHead::new(256, 128, &train),
                    &head_path,
                )
                .unwrap()
            });
            let prompt = ccl::model::checkpoint::load_prompt(&path, &backbone, &train)
                .unwrap()
                .map(|p| p.with_dropout(config.prompt.dropout()));
            assert_eq!(prompt.is_some(), reference.prompt.is_some());
            let mut learner = ContinualLearner::new(
                Encoder {
                    backbone,
                    head,
                    prompt,
                },
                method(variant).unwrap(),
                config.clone(),
                256,
                &train,
            );
            let log = learner.train_step(&set, 1, 9, false).unwrap();
            (kind, log.losses, log.distillation)
        })
        .collect()
}

/// Every batch's loss and KD term agree with the first backend's within `tolerance`
/// (relative, or absolute below 1 and 0.01).
fn assert_agree(results: &[(BackendKind, Vec<f64>, Vec<f64>)], tolerance: f64) {
    let kinds: Vec<BackendKind> = results.iter().map(|r| r.0).collect();
    assert!(
        kinds.starts_with(&[BackendKind::Flex, BackendKind::Ndarray]),
        "{kinds:?}: flex and ndarray are always compared"
    );
    assert!(
        kinds.contains(&BackendKind::Wgpu) || std::env::var_os(common::SKIP_WGPU).is_some(),
        "{kinds:?}: wgpu left out of the comparison"
    );
    let (_, losses, kd) = &results[0];
    assert!(!losses.is_empty() && kd.len() == losses.len());
    for (kind, l, d) in &results[1..] {
        assert_eq!(l.len(), losses.len(), "{kind:?}: batches");
        for (b, (&l, &l0)) in l.iter().zip(losses).enumerate() {
            assert!(
                (l - l0).abs() < tolerance * l0.abs().max(1.0),
                "{kind:?}, batch {b}: loss {l} vs {l0}"
            );
        }
        for (b, (&d, &d0)) in d.iter().zip(kd).enumerate() {
            assert!(
                (d - d0).abs() < tolerance * d0.abs().max(1e-2),
                "{kind:?}, batch {b}: KD {d} vs {d0}"
            );
        }
    }
}

/// The tests that run in one child process (see [`common::isolated`]).
const ISOLATED: &[&str] = &[
    "a_check_failing_in_an_isolated_child_fails_the_test",
    "backends_agree_on_a_ccl_step",
    "backends_agree_on_a_lifelongpr_step",
];

/// A check that fails in the child process fails the test, and only that test.
#[test]
#[should_panic(expected = "failed in its child process")]
fn a_check_failing_in_an_isolated_child_fails_the_test() {
    common::isolated(
        ISOLATED,
        "a_check_failing_in_an_isolated_child_fails_the_test",
        || panic!("the child's check fails"),
    );
}

/// CCL's continual step: the key pass, the pool, the teacher and both losses all take part.
#[test]
fn backends_agree_on_a_ccl_step() {
    common::isolated(ISOLATED, "backends_agree_on_a_ccl_step", || {
        let results = step_on_every_backend(
            "ccl",
            &encoder(&flex(), 6),
            config("[contrastive]\nnegatives = 8\ncontinual_negatives = \"all\""),
        );
        assert_agree(&results, 1e-3);
    });
}

/// LifelongPR's continual step: the prompt's stage (backbone frozen), then the backbone's
/// (prompt frozen), triplet and structure-aware KD over the memory pairs, every batch after the
/// first computed from weights the step has updated. The prompt's dropout is off (with it, each
/// backend draws its own masks), and the optimiser is SGD: Adam's first update is lr × sign(g),
/// so a gradient that is zero up to rounding moves its weight a whole step one way or the other.
#[test]
fn backends_agree_on_a_lifelongpr_step() {
    common::isolated(ISOLATED, "backends_agree_on_a_lifelongpr_step", || {
        let device = flex();
        let mut reference = encoder_without_head(&device, 6);
        reference.prompt = Some(ccl::model::prompt::Prompt::new(3, &device));
        let config = toml::from_str(
            "epochs = 1\npairs_per_batch = 4\naugment = false\n[optimizer]\nkind = \"sgd\"\nlearning_rate = 0.01\n[prompt]\ndropout = 0.0",
        )
        .unwrap();
        let results = step_on_every_backend("lifelongpr", &reference, config);
        assert_eq!(results[0].1.len(), 2, "one batch in each stage");
        // 1e-3, as for CCL's step: the reference weights come from the shared device RNG, so
        // beside other tests they vary, and for some draws the backends differed by 1.2e-4
        // relative (the second batch's KD term, wgpu 0.0889886 vs flex 0.0889993).
        assert_agree(&results, 1e-3);
    });
}
