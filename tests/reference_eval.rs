//! `eval` against the official evaluation (`../shared/reference/eval`).

mod common;
use anytop::eval::{evaluate, metrics::Mode, EvalOptions};

fn opts(shared: &std::path::Path, draws: bool) -> EvalOptions {
    EvalOptions {
        gt: shared.join("reference/chicken/motions"),
        gen: shared.join("reference/eval/generated"),
        skeletons: None,
        mode: Mode::Loc,
        seed: 10,
        repetitions: 10,
        draws: draws.then(|| shared.join("reference/eval/rng_draws.json")),
    }
}

fn close(a: f64, b: f64, what: &str) {
    assert!((a - b).abs() <= 1e-9 * b.abs().max(1.0), "{what}: ours {a} official {b}");
}

#[test]
fn metrics_match_official_with_seed_and_with_recorded_draws() {
    let Some(shared) = common::shared() else { return };
    let gold: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(shared.join("reference/eval/metrics_chicken.json")).unwrap()).unwrap();
    let per: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(shared.join("reference/eval/per_sample_chicken.json")).unwrap()).unwrap();
    for draws in [false, true] {
        let r = evaluate(&opts(&shared, draws)).unwrap();
        assert_eq!(r.order, vec!["Chicken"]);
        let p = &r.per_sample["Chicken"];
        let lists = [
            ("gt_intra_div_dist", &p.gt_intra_div_dist),
            ("local_diversity", &p.local_diversity),
            ("inter_diversity_dist", &p.inter_diversity_dist),
            ("intra_diversity_dist", &p.intra_diversity_dist),
            ("intra_div_gt_diff", &p.intra_div_gt_diff),
            ("global_diversity", &p.global_diversity),
            ("coverage_per_repetition", &p.coverage_per_repetition),
        ];
        for (k, ours) in lists {
            let g: Vec<f64> = serde_json::from_value(per[k].clone()).unwrap();
            assert_eq!(ours.len(), g.len(), "{k}");
            for (i, (a, b)) in ours.iter().zip(&g).enumerate() {
                close(*a, *b, &format!("{k}[{i}]"));
            }
        }
        let g: Vec<Vec<f64>> = serde_json::from_value(per["global_diversity_per_gt_clip"].clone()).unwrap();
        for (a, b) in p.global_diversity_per_gt_clip.iter().flatten().zip(g.iter().flatten()) {
            close(*a, *b, "global per GT clip");
        }
        for who in ["Chicken", "FINAL"] {
            for (m, v) in gold[who].as_object().unwrap() {
                let ours = r.metrics[who][m];
                close(ours.mean, v["mean"].as_f64().unwrap(), &format!("{who} {m} mean"));
                close(ours.std, v["std"].as_f64().unwrap(), &format!("{who} {m} std"));
            }
        }
    }
}
