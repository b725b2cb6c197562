//! Vision against the SITL renderer's ground truth: `scripts/bench-vision` renders the
//! scenarios (`benches/vision_scenarios.py`) and runs this. Usage:
//! `cargo test --bench vision_truth -- SCENARIO_DIR [--json] [--vo-only]` (test profile, opt-level 2); with `--json` the last
//! line is one JSON object with the figures.
//!
//! Definitions:
//! * drift: end-of-leg position error / path length, per VO leg; mean and p95 over legs;
//! * recall: accepted correct fixes / queries whose true footprint overlaps a keyframe
//!   (ground centre within 30 % of the footprint's short side of a keyframe's), over the
//!   crossings of the non-grass map; the grass crossing is reported on its own, and so are
//!   the crossings rendered with the sun moved (`light`: by minutes after the mapping);
//! * a false fix: an accepted fix more than 3 m from the truth (any scenario);
//! * fps: odometry frames / seconds inside `VisualOdometry::process`, one OpenCV thread;
//! * map MiB/km: map bytes / mapped path length.

use homeward::vision::camera::CameraModel;
use homeward::vision::config::VisionConfig;
use homeward::vision::eval::{
    InputErrors, QueryRecord, RelocRun, map_leg, percentile, run_reloc, run_vo,
};
use homeward::vision::keyframes::{KeyframeMap, OrbExtractor};
use homeward::vision::reloc::Relocalizer;
use serde_json::{Value, json};
use std::collections::HashMap;
use std::path::PathBuf;
use std::time::Instant;

const FALSE_FIX_M: f64 = 3.0;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args()
        .skip(1)
        .filter(|a| a != "--bench")
        .collect();
    let json_out = args.iter().any(|a| a == "--json");
    // The odometry legs only (a minute less per run when only the odometry changed).
    let vo_only = args.iter().any(|a| a == "--vo-only");
    let dir = PathBuf::from(
        args.iter()
            .find(|a| !a.starts_with("--"))
            .ok_or("usage: vision_truth SCENARIO_DIR [--json]")?,
    );
    opencv::core::set_num_threads(1)?;
    let manifest: Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("manifest.json"))?)?;
    let mut cfg = VisionConfig::sitl_default();
    // Overrides for measuring alternatives (documented in docs/vision.md).
    env_override("VISION_FEATURES", &mut cfg.map.features)?;
    env_override("VISION_RATIO", &mut cfg.reloc.ratio)?;
    env_override("VISION_MIN_INLIERS", &mut cfg.reloc.min_inliers)?;
    env_override("VISION_INLIER_M", &mut cfg.reloc.inlier_m)?;
    env_override("VISION_GUIDED_RADIUS_M", &mut cfg.reloc.guided_radius_m)?;
    env_override("VISION_AMBIGUITY_RATIO", &mut cfg.reloc.ambiguity_ratio)?;
    env_override("VISION_REFINE_POSE", &mut cfg.reloc.refine_pose)?;
    env_override("VISION_VO_CORNERS", &mut cfg.vo.max_corners)?;
    env_override("VISION_KLT_WINDOW", &mut cfg.vo.klt_window_px)?;
    env_override("VISION_KLT_LEVELS", &mut cfg.vo.klt_levels)?;
    env_override("VISION_VO_DOWNSCALE", &mut cfg.vo.downscale)?;
    env_override("VISION_KLT_ITERATIONS", &mut cfg.vo.klt_iterations)?;
    env_override("VISION_KLT_EPSILON", &mut cfg.vo.klt_epsilon_px)?;
    env_override("VISION_VO_MIN_TRACKED", &mut cfg.vo.min_tracked)?;
    // The bench georeferences its keyframes with the renderer's truth: no map error to add
    // to a fix's covariance (in flight, map_sigma_m stands for the autopilot's GPS error).
    cfg.reloc.map_sigma_m = 0.0;
    // As the daemon runs it with the default homing.alpha_deg (10): a fix is accepted at
    // the heading error the planner allows (docs/vision.md).
    cfg.reloc.max_rotation_deg = 10.0;
    cfg.validate()?;
    let cam = CameraModel::new(&cfg.camera)?;
    let scenarios = manifest["scenarios"]
        .as_array()
        .ok_or("manifest: no scenarios")?;
    let wall = Instant::now();

    let mut drifts = Vec::new();
    // Autopilot inputs with plausible EKF errors: 1 deg yaw, 0.3 deg roll and pitch, 1 % height.
    let perturbed = InputErrors {
        yaw_bias_deg: 1.0,
        tilt_bias_deg: 0.3,
        height_scale_error: 0.01,
    };
    let mut drifts_perturbed = Vec::new();
    let (mut vo_frames, mut vo_s) = (0usize, 0.0f64);
    let mut legs = Vec::new();
    for s in scenarios.iter().filter(|s| s["kind"] == "vo") {
        let dir = PathBuf::from(s["dir"].as_str().unwrap_or_default());
        let r = run_vo(&dir, &cfg, InputErrors::default())?;
        let rp = run_vo(&dir, &cfg, perturbed)?;
        drifts_perturbed.push(rp.drift_pct);
        eprintln!(
            "vo {:6}: {:5.0} m, end error {:6.2} m = {:5.2} % (worst along the leg {:5.2} %; with input errors {:5.2} %), {} frames, {} lost, {:.0} fps",
            s["name"].as_str().unwrap_or("?"),
            r.path_m,
            r.final_err_m,
            r.drift_pct,
            r.max_drift_pct,
            rp.drift_pct,
            r.frames,
            r.lost,
            r.frames as f64 / r.track_s
        );
        drifts.push(r.drift_pct);
        vo_frames += r.frames;
        vo_s += r.track_s;
        legs.push(json!({"name": s["name"], "leg": s["leg"], "drift_pct": r.drift_pct, "drift_pct_input_errors": rp.drift_pct, "max_drift_pct": r.max_drift_pct, "lost": r.lost}));
    }
    if vo_only {
        let mean = drifts.iter().sum::<f64>() / drifts.len().max(1) as f64;
        let mean_e = drifts_perturbed.iter().sum::<f64>() / drifts_perturbed.len().max(1) as f64;
        eprintln!(
            "vo: drift mean {mean:.2} %, p95 {:.2} %; with input errors mean {mean_e:.2} %, p95 {:.2} %",
            percentile(&drifts, 95.0),
            percentile(&drifts_perturbed, 95.0)
        );
        return Ok(());
    }

    let mut maps: HashMap<String, KeyframeMap> = HashMap::new();
    let mut triangulated = Vec::new();
    let (mut map_bytes, mut map_km, mut map_s) = (0usize, 0.0f64, 0.0f64);
    for s in scenarios.iter().filter(|s| s["kind"] == "map") {
        let mut m = KeyframeMap::new(cfg.map.clone());
        let mut orb = OrbExtractor::new(cfg.map.features, cam.clone())?;
        let t = Instant::now();
        let path_m = map_leg(
            &PathBuf::from(s["dir"].as_str().unwrap_or_default()),
            &cfg,
            &mut m,
            &mut orb,
        )?;
        map_s += t.elapsed().as_secs_f64();
        // Points triangulated (an altitude of their own, not their keyframe's ground plane).
        let (tri, pts) = m.iter().fold((0usize, 0usize), |(t, n), k| {
            let plane = k.camera_alt_m - k.height_m;
            let own = k
                .point_alt_m
                .iter()
                .filter(|&&a| (a - plane).abs() > 1e-3)
                .count();
            (t + own, n + k.point_alt_m.len())
        });
        eprintln!(
            "map {:5}: {:5.0} m, {} keyframes, {:.1} KiB, {:.0} % of the points triangulated",
            s["name"].as_str().unwrap_or("?"),
            path_m,
            m.len(),
            m.bytes() as f64 / 1024.0,
            100.0 * tri as f64 / pts.max(1) as f64
        );
        triangulated.push(tri as f64 / pts.max(1) as f64);
        map_bytes += m.bytes();
        map_km += path_m / 1000.0;
        maps.insert(s["name"].as_str().unwrap_or_default().to_string(), m);
    }

    let mut reloc = Relocalizer::new(
        cfg.reloc.clone(),
        OrbExtractor::new(cfg.map.features, cam.clone())?,
    );
    let mut main_q: Vec<QueryRecord> = Vec::new();
    let mut grass_q: Vec<QueryRecord> = Vec::new();
    let mut false_q: Vec<QueryRecord> = Vec::new();
    // Crossings rendered with the sun moved (`light_min`), by minutes: reported on their own.
    let mut light_q: std::collections::BTreeMap<u64, Vec<QueryRecord>> = Default::default();
    for s in scenarios
        .iter()
        .filter(|s| s["kind"] == "cross" || s["kind"] == "falsefix")
    {
        let m = maps
            .get(s["map"].as_str().unwrap_or_default())
            .ok_or("manifest: unknown map")?;
        let falsefix = s["kind"] == "falsefix";
        let run = if falsefix {
            let o = &s["prior_offset_m"];
            RelocRun {
                prior_offset_m: [o[0].as_f64().unwrap_or(0.0), o[1].as_f64().unwrap_or(0.0)],
                // The gate opened to 3 + 0.05 x 2000 = 103 m: the mapped leg is inside it.
                since_fix0_m: 2000.0,
                query_every: 3,
                apply_fixes: false,
                errors: InputErrors::default(),
            }
        } else {
            // A drifted start: 150 m since the last fix, 4.5 m off (60 % of the bound).
            RelocRun {
                prior_offset_m: [3.0, -3.36],
                since_fix0_m: 150.0,
                query_every: 3,
                apply_fixes: true,
                errors: InputErrors::default(),
            }
        };
        let q = run_reloc(
            &PathBuf::from(s["dir"].as_str().unwrap_or_default()),
            &cfg,
            m,
            &mut reloc,
            run,
        )?;
        let eligible = q.iter().filter(|r| r.eligible).count();
        let good = q
            .iter()
            .filter(|r| r.eligible && r.err_m.is_some_and(|e| e <= FALSE_FIX_M))
            .count();
        let bad = q
            .iter()
            .filter(|r| r.err_m.is_some_and(|e| e > FALSE_FIX_M))
            .count();
        let gate = q.iter().filter(|r| r.gate_rejected).count();
        eprintln!(
            "{} {:7}: {} queries, {} eligible, {} correct fixes, {} false fixes, {} gate rejections",
            s["kind"].as_str().unwrap_or("?"),
            s["name"].as_str().unwrap_or("?"),
            q.len(),
            eligible,
            good,
            bad,
            gate
        );
        if std::env::var_os("VISION_BENCH_VERBOSE").is_some() {
            for r in q.iter().filter(|r| r.eligible && !r.fixed) {
                eprintln!("  missed seq {}: {:?}", r.seq, r.rejection);
            }
            for r in q
                .iter()
                .filter(|r| r.err_m.is_some_and(|e| e > FALSE_FIX_M))
            {
                eprintln!(
                    "  false fix seq {}: {:.1} m off, (inliers, ratio) {:?}",
                    r.seq,
                    r.err_m.unwrap_or(f64::NAN),
                    r.inliers
                );
                if let Some((id, fix, truth)) = r.fix_at
                    && let Some(kf) = m.get(id)
                {
                    eprintln!(
                        "    fix {fix:.1?} truth {truth:.1?}; keyframe {id} camera {:.1?} ground centre {:.1?} at {:.1} m above home, {:.1} m above its ground",
                        kf.camera_m, kf.ground_center_m, kf.camera_alt_m, kf.height_m
                    );
                }
            }
        }
        if falsefix {
            false_q.extend(q);
        } else if let Some(minutes) = light_minutes(s) {
            light_q.entry(minutes).or_default().extend(q);
        } else if s["grass"].as_bool().unwrap_or(false) {
            grass_q.extend(q);
        } else {
            main_q.extend(q);
        }
    }
    let recall = |q: &[QueryRecord]| {
        let e = q.iter().filter(|r| r.eligible).count();
        let ok = q
            .iter()
            .filter(|r| r.eligible && r.err_m.is_some_and(|e| e <= FALSE_FIX_M))
            .count();
        if e == 0 {
            f64::NAN
        } else {
            ok as f64 / e as f64
        }
    };
    // Covariance check: a correct fix's error against its one-sigma (per axis, isotropic:
    // a 2-D Gaussian puts 86.5 % within 2 sigma, 98.9 % within 3).
    let within = |k: f64| {
        let fixes: Vec<&QueryRecord> = main_q
            .iter()
            .chain(grass_q.iter())
            .filter(|r| r.err_m.is_some_and(|e| e <= FALSE_FIX_M))
            .collect();
        let n = fixes
            .iter()
            .filter(|r| match (r.err_m, r.sigma_m) {
                (Some(e), Some(s)) => e <= k * s,
                _ => false,
            })
            .count();
        n as f64 / fixes.len().max(1) as f64
    };
    let errs: Vec<f64> = main_q
        .iter()
        .chain(grass_q.iter())
        .filter_map(|r| r.err_m.filter(|&e| e <= FALSE_FIX_M))
        .collect();
    let all: Vec<&QueryRecord> = main_q.iter().chain(&grass_q).chain(&false_q).collect();
    let false_fixes = all
        .iter()
        .filter(|r| r.err_m.is_some_and(|e| e > FALSE_FIX_M))
        .count();
    let qtimes: Vec<f64> = all
        .iter()
        .filter(|r| r.query_s > 0.0005)
        .map(|r| 1000.0 * r.query_s)
        .collect();
    // Fix error with the autopilot's attitude and height off as after a GPS cut on PX4 SIH
    // (roll and pitch 2 deg each, yaw 1 deg, height 8 % high), with and without the pose
    // refinement (reloc.refine_pose), over the crossings.
    let input_errors = InputErrors {
        yaw_bias_deg: 1.0,
        tilt_bias_deg: 2.0,
        height_scale_error: 0.08,
    };
    let err_with_input_errors =
        |refine: bool| -> Result<(Vec<f64>, usize), Box<dyn std::error::Error>> {
            let mut c = cfg.reloc.clone();
            c.refine_pose = refine;
            let mut rl = Relocalizer::new(c, OrbExtractor::new(cfg.map.features, cam.clone())?);
            let (mut errs, mut eligible) = (Vec::new(), 0);
            for s in scenarios.iter().filter(|s| {
                s["kind"] == "cross"
                    && !s["grass"].as_bool().unwrap_or(false)
                    && light_minutes(s).is_none()
            }) {
                let m = maps
                    .get(s["map"].as_str().unwrap_or_default())
                    .ok_or("manifest: unknown map")?;
                let run = RelocRun {
                    prior_offset_m: [3.0, -3.36],
                    since_fix0_m: 150.0,
                    query_every: 3,
                    apply_fixes: true,
                    errors: input_errors,
                };
                let q = run_reloc(
                    &PathBuf::from(s["dir"].as_str().unwrap_or_default()),
                    &cfg,
                    m,
                    &mut rl,
                    run,
                )?;
                eligible += q.iter().filter(|r| r.eligible).count();
                errs.extend(q.iter().filter_map(|r| r.err_m));
            }
            Ok((errs, eligible))
        };
    let (errs_refined, eligible_ie) = err_with_input_errors(true)?;
    let (errs_rigid, _) = err_with_input_errors(false)?;
    eprintln!(
        "fixes with input errors: refined {} fixes, median {:.2} m, p95 {:.2} m; 2-D fit only {} fixes, median {:.2} m, p95 {:.2} m ({} eligible)",
        errs_refined.len(),
        percentile(&errs_refined, 50.0),
        percentile(&errs_refined, 95.0),
        errs_rigid.len(),
        percentile(&errs_rigid, 50.0),
        percentile(&errs_rigid, 95.0),
        eligible_ie
    );
    let light: serde_json::Map<String, Value> = light_q
        .iter()
        .map(|(minutes, q)| {
            let errs: Vec<f64> = q
                .iter()
                .filter_map(|r| r.err_m.filter(|&e| e <= FALSE_FIX_M))
                .collect();
            let figures = json!({
                "reloc_recall": recall(q),
                "reloc_queries_eligible": q.iter().filter(|r| r.eligible).count(),
                "reloc_fixes": errs.len(),
                "reloc_err_m_median": percentile(&errs, 50.0),
                "reloc_err_m_p95": percentile(&errs, 95.0),
                "false_fixes": q.iter().filter(|r| r.err_m.is_some_and(|e| e > FALSE_FIX_M)).count(),
            });
            (minutes.to_string(), figures)
        })
        .collect();
    let out = json!({
        "light": light,
        "reloc_err_m_median_input_errors_refined": percentile(&errs_refined, 50.0),
        "reloc_err_m_p95_input_errors_refined": percentile(&errs_refined, 95.0),
        "reloc_fixes_input_errors_refined": errs_refined.len(),
        "reloc_err_m_median_input_errors_2d": percentile(&errs_rigid, 50.0),
        "reloc_err_m_p95_input_errors_2d": percentile(&errs_rigid, 95.0),
        "reloc_fixes_input_errors_2d": errs_rigid.len(),
        "reloc_eligible_input_errors": eligible_ie,
        "vo_drift_pct_mean": drifts.iter().sum::<f64>() / drifts.len().max(1) as f64,
        "vo_drift_pct_p95": percentile(&drifts, 95.0),
        "vo_legs": drifts.len(),
        "vo_drift_pct_mean_input_errors": drifts_perturbed.iter().sum::<f64>() / drifts_perturbed.len().max(1) as f64,
        "vo_drift_pct_p95_input_errors": percentile(&drifts_perturbed, 95.0),
        "reloc_recall": recall(&main_q),
        "reloc_recall_grass": recall(&grass_q),
        "reloc_queries_eligible": main_q.iter().filter(|r| r.eligible).count(),
        "reloc_err_m_median": percentile(&errs, 50.0),
        "reloc_err_m_p95": percentile(&errs, 95.0),
        "reloc_fixes": errs.len(),
        "false_fixes": false_fixes,
        "reloc_within_2sigma": within(2.0),
        "reloc_within_3sigma": within(3.0),
        "false_fix_queries": false_q.len(),
        "gate_rejections": all.iter().filter(|r| r.gate_rejected).count(),
        "fps": vo_frames as f64 / vo_s.max(1e-9),
        "reloc_query_ms_median": percentile(&qtimes, 50.0),
        "reloc_query_ms_p95": percentile(&qtimes, 95.0),
        "map_mib_per_km": map_bytes as f64 / 1_048_576.0 / map_km.max(1e-9),
        "map_triangulated_fraction": triangulated.iter().sum::<f64>() / triangulated.len().max(1) as f64,
        "map_build_s": map_s,
        "wall_s": wall.elapsed().as_secs_f64(),
        "legs": legs,
    });
    if json_out {
        println!("{out}");
    } else {
        println!("{}", serde_json::to_string_pretty(&out)?);
    }
    Ok(())
}

/// The `light_min` of a crossing rendered with the sun moved (none for the others).
fn light_minutes(s: &Value) -> Option<u64> {
    s["light_min"].as_u64().filter(|&m| m > 0)
}

/// The setting `slot` from the environment variable `name` when it is set; an error naming
/// it when it does not parse as the setting's type.
fn env_override<T: std::str::FromStr>(name: &str, slot: &mut T) -> Result<(), String> {
    match std::env::var(name) {
        Ok(v) => v
            .parse()
            .map(|x| *slot = x)
            .map_err(|_| format!("{name}={v:?}: not a number of the setting's type")),
        Err(_) => Ok(()),
    }
}
