//! `homeward._homeward`: the Rust side of the Python package `homeward` (the Python side,
//! `homeward/__init__.py`, turns these JSON answers into dicts and NumPy arrays). Each call
//! is the library's own code path, the one the command line runs: `inspect`, `plan`, `study`.

use homeward::inspect::{export, html, read, summarize};
use homeward::planner::{DriftBound, Footprint, Strategy};
use homeward::study::{self as hstudy, StudyConfig};
use pyo3::exceptions::{PyOSError, PyValueError};
use pyo3::prelude::*;
use serde_json::{Value, json};

/// Reads a flight record (a flight folder, or a state directory = its latest flight) and
/// returns it as one JSON text: `summary` (as `homeward inspect --json`), the tables and
/// `notes`.
#[pyfunction]
fn read_flight(py: Python<'_>, path: std::path::PathBuf) -> PyResult<String> {
    py.allow_threads(|| {
        let r = read(&path).map_err(PyOSError::new_err)?;
        let s = summarize(&r);
        let gps = homeward::inspect::summary::gps_track(&r);
        let v = json!({
            "dir": r.dir.display().to_string(),
            "version": r.version,
            "manifest": r.manifest,
            "closing": r.closing,
            "summary": s.json(),
            "events": r.events,
            "estimates": r.estimates.iter().map(|e| {
                let a = e.autopilot_m.unwrap_or([f64::NAN, f64::NAN]);
                [e.at.t_s, e.at.xy_m[0], e.at.xy_m[1], e.sigma_m, a[0], a[1]]
            }).collect::<Vec<_>>(),
            "fixes": r.fixes.iter().map(|f| {
                let c = f.correction_m.unwrap_or([f64::NAN, f64::NAN]);
                [f.at.t_s, f.at.xy_m[0], f.at.xy_m[1], f.sigma_m, c[0], c[1]]
            }).collect::<Vec<_>>(),
            "keyframes": r.keyframes.iter().map(|k| [k.enu_m[0], k.enu_m[1], k.enu_m[2], k.lat_lon_alt[0], k.lat_lon_alt[1], k.lat_lon_alt[2]]).collect::<Vec<_>>(),
            "gps": gps,
            "setpoints": r.setpoints.iter().map(|(t, kind, p)| json!({"t_s": t, "kind": kind, "position": p})).collect::<Vec<_>>(),
            "plans": r.plans,
            "tlog_counts": r.tlog.counts,
            "notes": r.notes,
        });
        Ok(v.to_string())
    })
}

/// The exports of a record: `what` is `geojson`, `kml` or `html`.
#[pyfunction]
fn export_flight(py: Python<'_>, path: std::path::PathBuf, what: &str) -> PyResult<String> {
    let what = what.to_string();
    py.allow_threads(move || {
        let r = read(&path).map_err(PyOSError::new_err)?;
        let s = summarize(&r);
        let l = export::layers(&r, &s);
        match what.as_str() {
            "geojson" => export::geojson(&l).map_err(PyValueError::new_err),
            "kml" => export::kml(&l).map_err(PyValueError::new_err),
            "html" => Ok(html::report(&r, &s, &l)),
            other => Err(PyValueError::new_err(format!(
                "what: {other:?}; one of geojson, kml, html"
            ))),
        }
    })
}

/// One `homeward plan` request (JSON text) answered (JSON text), as the service does.
#[pyfunction]
fn plan(py: Python<'_>, request: &str) -> String {
    let request = request.to_string();
    py.allow_threads(move || homeward::plan_service::answer(&request))
}

fn get<'a>(o: &'a Value, k: &str) -> Option<&'a Value> {
    o.get(k).filter(|v| !v.is_null())
}

fn study_config(o: &Value) -> Result<(StudyConfig, usize), String> {
    let known = [
        "vertices",
        "side_m",
        "graphs",
        "runs",
        "drift_ratio",
        "alpha_deg",
        "seed",
        "threads",
        "strategy",
        "drift_model",
        "crossing",
        "family",
        "reloc_radius_m",
    ];
    if let Some(m) = o.as_object()
        && let Some(k) = m.keys().find(|k| !known.contains(&k.as_str()))
    {
        return Err(format!(
            "{k}: unknown argument; known: {}",
            known.join(", ")
        ));
    }
    let uint = |k: &str, d: u64| -> Result<u64, String> {
        match get(o, k) {
            None => Ok(d),
            Some(v) => v
                .as_u64()
                .ok_or(format!("{k}: {v} is not a whole number >= 0")),
        }
    };
    let float = |k: &str, d: f64| -> Result<f64, String> {
        match get(o, k) {
            None => Ok(d),
            Some(v) => v.as_f64().ok_or(format!("{k}: {v} is not a number")),
        }
    };
    let text = |k: &str, d: &str| -> Result<String, String> {
        match get(o, k) {
            None => Ok(d.to_string()),
            Some(v) => v
                .as_str()
                .map(str::to_string)
                .ok_or(format!("{k}: {v} is not a string")),
        }
    };
    let drift = match get(o, "alpha_deg") {
        Some(_) => {
            DriftBound::from_deg(float("alpha_deg", 0.0)?).map_err(|e| format!("alpha_deg: {e}"))?
        }
        None => {
            let r = float("drift_ratio", 0.05)?;
            DriftBound::from_ratio(r).map_err(|e| format!("drift_ratio: {e}"))?
        }
    };
    let strategy = match get(o, "strategy") {
        Some(_) => text("strategy", "")?
            .parse::<Strategy>()
            .map_err(|e| e.to_string())?,
        None => Strategy::DEFAULT,
    };
    let vertices = usize::try_from(uint("vertices", 10)?).map_err(|e| e.to_string())?;
    let side_m = float("side_m", 500.0)?;
    let graphs = usize::try_from(uint("graphs", 1000)?).map_err(|e| e.to_string())?;
    let runs = usize::try_from(uint("runs", 100)?).map_err(|e| e.to_string())?;
    if vertices < 2 {
        return Err(format!(
            "vertices: {vertices}; at least 2 (goal and GPS-loss point)"
        ));
    }
    if !(side_m.is_finite() && side_m > 0.0) {
        return Err(format!("side_m: {side_m}; must be a positive length"));
    }
    if graphs == 0 || runs == 0 {
        return Err("graphs and runs must be at least 1".into());
    }
    let dm = text("drift_model", "constant")?;
    let drift_model = hstudy::DriftModel::parse(&dm).ok_or(format!(
        "drift_model: unknown {dm:?}; known: {}",
        hstudy::DriftModel::NAMES.join(", ")
    ))?;
    let cr = text("crossing", "first")?;
    let crossing = hstudy::CrossingRule::parse(&cr)
        .ok_or(format!("crossing: unknown {cr:?}; known: first, barrier"))?;
    let fam = text("family", "random")?;
    let family = hstudy::GraphFamily::parse(&fam).ok_or(format!(
        "family: unknown {fam:?}; known: {}",
        hstudy::GraphFamily::NAMES.join(", ")
    ))?;
    let w = float("reloc_radius_m", 0.0)?;
    let reloc_radius_m = Footprint::new(w)
        .map_err(|e| format!("reloc_radius_m: {e}"))?
        .radius_m();
    let threads = usize::try_from(uint("threads", 0)?).map_err(|e| e.to_string())?;
    Ok((
        StudyConfig {
            family,
            vertices,
            side_m,
            graphs,
            runs,
            drift,
            seed: uint("seed", 1)?,
            strategy,
            flight: hstudy::FlightModel {
                drift: drift_model,
                crossing,
                reloc_radius_m,
            },
        },
        threads,
    ))
}

/// Runs a study (the arguments of `homeward study`, as a JSON object with the same names
/// in snake case) and returns its report as `homeward study --json` prints it.
#[pyfunction]
fn study(py: Python<'_>, args: &str) -> PyResult<String> {
    let args: Value =
        serde_json::from_str(args).map_err(|e| PyValueError::new_err(e.to_string()))?;
    let (cfg, threads) = study_config(&args).map_err(PyValueError::new_err)?;
    py.allow_threads(move || {
        let (report, _) = hstudy::run_study(&cfg, threads, &|| {})
            .map_err(|e| PyOSError::new_err(e.to_string()))?;
        serde_json::to_string(&report).map_err(|e| PyValueError::new_err(e.to_string()))
    })
}

/// The module.
#[pymodule]
fn _homeward(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(read_flight, m)?)?;
    m.add_function(wrap_pyfunction!(export_flight, m)?)?;
    m.add_function(wrap_pyfunction!(plan, m)?)?;
    m.add_function(wrap_pyfunction!(study, m)?)?;
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    Ok(())
}
