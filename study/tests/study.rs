//! End-to-end study on generated episodes with planted heads: label → htmp → select → sweep →
//! compare → report must find the planted heads and detect the planted deviations.

use std::collections::BTreeSet;

use navheads_heads::log::{LogFormat, ReadOptions, read_logs};
use navheads_study::labels::{LabelerConfig, Labels};
use navheads_study::r2r::R2rIndex;
use navheads_study::select::{HTMP_TOP_RATIO, TOP_HEADS};
use navheads_study::study;
use navheads_study::sweep::{Selection, SweepGrid};
use navheads_study::synth::{SynthConfig, write_study};

#[test]
fn planted_heads_are_found_and_deviations_detected() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = SynthConfig::default();
    let files = write_study(&cfg, dir.path()).unwrap();
    let logs = vec![files.log.clone()];
    let all = || read_logs(&logs, Some(LogFormat::Navheads), ReadOptions::default()).unwrap();

    let r2r = R2rIndex::read(&[&files.episodes]).unwrap();
    let labelled = study::label(&r2r, all(), &LabelerConfig::default()).unwrap();
    assert!(labelled.missing.is_empty());
    let c = labelled.counts;
    eprintln!("{c:?}");
    assert_eq!(
        c.only_normal + c.only_anomaly + c.normal_to_anomaly,
        cfg.episodes
    );
    assert!(
        c.normal_to_anomaly > 30 && c.only_anomaly > 0 && c.only_normal > 80,
        "{c:?}"
    );
    let labels = Labels::from_rows(&labelled.rows);

    let with_matrices = read_logs(
        &logs,
        None,
        ReadOptions {
            heads: None,
            matrices: true,
        },
    )
    .unwrap();
    let htmp = study::htmp(with_matrices, HTMP_TOP_RATIO).unwrap();
    let top4: BTreeSet<_> = htmp.ranking.iter().take(4).map(|e| e.head).collect();
    assert_eq!(
        top4,
        cfg.aligned_heads.iter().copied().collect(),
        "{:?}",
        &htmp.ranking[..6]
    );

    let ranking = study::select(all(), &labels, None, TOP_HEADS).unwrap();
    let top2: BTreeSet<_> = ranking.head_order().into_iter().take(2).collect();
    assert_eq!(
        top2,
        cfg.nav_heads.iter().copied().collect(),
        "{:?}",
        &ranking.ranking[..4]
    );
    assert!(
        ranking.ranking[1].d > 2.0 * ranking.ranking[2].d,
        "{:?}",
        &ranking.ranking[..4]
    );

    let order = ranking.head_order();
    let opts = ReadOptions {
        heads: Some(order.iter().copied().collect()),
        matrices: false,
    };
    let set = study::study_set(read_logs(&logs, None, opts).unwrap(), &labels, &order).unwrap();
    let result = study::sweep(&set, &SweepGrid::default(), &|_| ()).unwrap();
    let best = &result.best;
    eprintln!("{best:?}");
    assert_eq!(
        result.rows.len(),
        9_000,
        "W, K, P in 1..=10 and nine thresholds"
    );
    assert_eq!(best.selection, Selection::FerBand);
    assert!(
        best.k <= 2 && best.heads.iter().all(|h| cfg.nav_heads.contains(h)),
        "{best:?}"
    );
    assert!(best.edr > 0.8 && best.fer <= 0.10, "{best:?}");

    let config = best.detector_config();
    let set_k = study::study_set(all(), &labels, &config.heads).unwrap();
    let cmp = study::compare(&set_k, &config).unwrap();
    eprintln!("{}", cmp.to_markdown());
    let ours = cmp.rows.iter().find(|r| r.method == "Ours").unwrap();
    assert!((ours.all.edr - best.edr).abs() < 1e-12 && (ours.all.fer - best.fer).abs() < 1e-12);
    for r in &cmp.rows {
        assert!(
            r.method == "Ours" || r.all.gap < ours.all.gap,
            "{} beats ours",
            r.method
        );
    }
    // The step-count control fires wherever ours could first: every normal episode ours
    // false-alarms in, it does too.
    let step_count = cmp.rows.iter().find(|r| r.method == "Step count").unwrap();
    assert_eq!(step_count.rule, ours.rule);
    assert!(step_count.all.fer >= ours.all.fer, "{step_count:?}");

    let out = std::env::var("NAVHEADS_KEEP_REPORT")
        .map_or_else(|_| dir.path().join("report"), std::path::PathBuf::from);
    let files = study::report(&set, &ranking, &config, None, &out).unwrap();
    assert_eq!(files.figures.len(), 6);
    for f in &files.figures {
        let img = image::open(f).unwrap();
        assert_eq!((img.width(), img.height()), (900, 540));
    }
    assert!(
        std::fs::read_to_string(&files.summary)
            .unwrap()
            .contains("## Head ranking")
    );
}
