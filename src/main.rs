//! The `homeward` command line: thin wiring over the library.

use anyhow::{Context, Result, bail};
use clap::{Args, Parser, Subcommand};
use homeward::planner::{DriftBound, Footprint, Strategy};
use homeward::study::{self, StudyConfig, StudyReport};
use indicatif::{ProgressBar, ProgressStyle};
use std::io::{self, IsTerminal, Write};
use std::path::PathBuf;

#[derive(Parser)]
#[command(
    name = "homeward",
    version,
    about = "Brings a drone home when GPS fails"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Monte-Carlo study of the shortcut planner on random graphs (paper section 5.1).
    Study(StudyArgs),
    /// The paper's Table 1: the three data sets of section 5.1, next to the paper's figures.
    Table1(Table1Args),
    /// JSON-lines planning service on stdin/stdout: one answer line per request line.
    Plan,
    /// Planning latency over random-walk, lattice, lawnmower and straight-line maps: one
    /// planning step, and one whole `homeward plan` answer (median and max).
    BenchStep(BenchStepArgs),
    /// Every strategy on the three Table 1 data sets, as a Markdown table.
    Compare(Table1Args),
    /// The daemon: maps the flown path while GPS is good, detects GPS loss, takes control
    /// (PX4 OFFBOARD, ArduPilot GUIDED) when armed, airborne, enabled and ready, and flies
    /// home on drift-bounded shortcuts; JSON-line events on stdout (docs/daemon.md).
    Run {
        /// Configuration file.
        #[arg(long, default_value = "config/homeward.toml")]
        config: PathBuf,
        /// Override link.connection.
        #[arg(long)]
        connection: Option<String>,
    },
    /// Inspect flight records (a flight folder, or a state directory = its latest flight):
    /// summary, JSON, HTML report, GeoJSON, KML (docs/inspect.md).
    Inspect {
        /// Flight folders or state directories; several: a comparison table too.
        #[arg(required = true)]
        paths: Vec<PathBuf>,
        /// One JSON object per flight (keys in docs/inspect.md).
        #[arg(long)]
        json: bool,
        /// Write a self-contained offline HTML report of the first flight.
        #[arg(long, value_name = "FILE")]
        html: Option<PathBuf>,
        /// Write the first flight as GeoJSON (WGS84).
        #[arg(long, value_name = "FILE")]
        geojson: Option<PathBuf>,
        /// Write the first flight as KML (WGS84).
        #[arg(long, value_name = "FILE")]
        kml: Option<PathBuf>,
    },
    /// Calibrate a camera from chessboard images (OpenCV): prints the `[vision.camera]`
    /// section (docs/vision.md, "Calibrating a real camera").
    Calibrate {
        /// Images of the board taken with the camera as mounted (10-20, tilted every way).
        #[arg(required = true)]
        images: Vec<PathBuf>,
        /// Inner corners of the board, COLSxROWS (a board of 10 x 7 squares is 9x6).
        #[arg(long, default_value = "9x6")]
        board: String,
        /// Side of a square, millimetres.
        #[arg(long)]
        square_mm: f64,
        /// Estimate the radial term k3 too (wide-angle lenses; views must reach the image
        /// corners). Default: k3 = 0.
        #[arg(long)]
        free_k3: bool,
    },
    /// Measure a live camera source's delivery latency against the exposure time its frames
    /// carry (the SITL renderer's raw stream with `--raw-stamp`): how late the stamps are
    /// with `camera.latency_ms` subtracted (docs/vision.md, "A real camera device").
    CameraLatency {
        /// The source, as `vision.frames` (e.g. `gst:tcpclientsrc port=5611 ! rawvideoparse
        /// width=640 height=480 format=gray8 ! appsink drop=true max-buffers=1 sync=false`).
        #[arg(long)]
        frames: String,
        /// A daemon configuration: its `[vision.camera]` size and `latency_ms`.
        #[arg(long)]
        config: Option<PathBuf>,
        /// The latency to subtract, ms (overrides the configuration's `camera.latency_ms`).
        #[arg(long)]
        latency_ms: Option<f64>,
        /// Frames to measure.
        #[arg(long, default_value_t = 200)]
        frames_n: usize,
        /// Frames read and not measured first (a starting pipeline delivers what queued).
        #[arg(long, default_value_t = 5)]
        warm_up: usize,
        /// One JSON object instead of text.
        #[arg(long)]
        json: bool,
    },
    /// Check a configuration file: every problem is listed with its key and value.
    CheckConfig {
        /// The file (TOML).
        #[arg(default_value = "config/homeward.toml")]
        path: PathBuf,
    },
}

#[derive(Args)]
struct BenchStepArgs {
    /// Keyframe counts to measure.
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "10,100,1000,10000,100000"
    )]
    vertices: Vec<usize>,
    /// Maps per kind and keyframe count (seeds 1..=maps).
    #[arg(long, default_value_t = 50)]
    maps: usize,
    /// Kinds of maps: walk (random walk with turns), grid (random walk on a lattice),
    /// lawnmower, line.
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "walk,grid,lawnmower,line"
    )]
    kinds: Vec<String>,
    /// Strategy (default: the project's default strategy).
    #[arg(long)]
    strategy: Option<String>,
    /// Print one JSON object per keyframe count.
    #[arg(long)]
    json: bool,
    /// Print the `homeward plan` request of the first kind and keyframe count (seed 1) and
    /// exit (for `/usr/bin/time -v homeward plan < request`).
    #[arg(long)]
    dump_request: bool,
}

#[derive(Args, Clone)]
struct CommonStudyArgs {
    /// Random graphs per data set.
    #[arg(long, default_value_t = 1000)]
    graphs: usize,
    /// Monte-Carlo runs per graph.
    #[arg(long, default_value_t = 100)]
    runs: usize,
    /// Maximal drift ratio (lateral error per distance flown); alpha = atan(ratio).
    #[arg(long, default_value_t = 0.05, conflicts_with = "alpha_deg")]
    drift_ratio: f64,
    /// Maximal angular drift alpha, degrees (instead of --drift-ratio).
    #[arg(long)]
    alpha_deg: Option<f64>,
    /// Seed of every random draw.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Worker threads (0: one per core).
    #[arg(long, default_value_t = 0)]
    threads: usize,
    /// Strategy: paper, retrace (default: the project's default strategy).
    #[arg(long)]
    strategy: Option<String>,
    /// Print one JSON object per data set as the last line(s).
    #[arg(long)]
    json: bool,
    /// Heading-error model of flown shortcuts: constant, extremes, extreme-left,
    /// extreme-right, gaussian, random-walk.
    #[arg(long, default_value = "constant")]
    drift_model: String,
    /// What relocalizes a flown shortcut: first (any mapped segment) or barrier.
    #[arg(long, default_value = "first")]
    crossing: String,
    /// Kind of mapped paths: random (the paper's), lawnmower, mission, orbit.
    #[arg(long, default_value = "random")]
    family: String,
    /// Relocalization radius w of the camera footprint, metres: a shortcut also relocalizes
    /// on entering within w of a mapped segment, and `homeward` plans with it. 0 (the
    /// default) is the paper's line model.
    #[arg(long, default_value_t = 0.0)]
    reloc_radius_m: f64,
}

#[derive(Args)]
struct StudyArgs {
    /// Vertices per random graph (first = goal, last = GPS-loss point).
    #[arg(long, default_value_t = 10)]
    vertices: usize,
    /// Side of the square the vertices are drawn in, metres.
    #[arg(long, default_value_t = 500.0)]
    side_m: f64,
    #[command(flatten)]
    common: CommonStudyArgs,
    /// Write one CSV row per graph to this file.
    #[arg(long)]
    csv: Option<PathBuf>,
    /// Print graph number I of this study as a `homeward plan` request and exit.
    #[arg(long, value_name = "I")]
    dump_graph: Option<usize>,
    /// Print graph number I and its first --trace-runs flights as one JSON object and exit.
    #[arg(long, value_name = "I")]
    trace_graph: Option<usize>,
    /// Flights printed by --trace-graph.
    #[arg(long, default_value_t = 20)]
    trace_runs: usize,
}

#[derive(Args)]
struct Table1Args {
    #[command(flatten)]
    common: CommonStudyArgs,
}

/// Paper's Table 1: (vertices, side_m, p50, p95, p99).
const TABLE1: [(usize, f64, f64, f64, f64); 3] = [
    (10, 500.0, 1.010, 1.160, 1.479),
    (10, 5000.0, 1.011, 1.139, 1.449),
    (100, 500.0, 1.002, 1.021, 1.093),
];

fn main() -> Result<()> {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("warn")),
        )
        .with_writer(io::stderr)
        .init();
    match Cli::parse().command {
        Command::Study(args) => cmd_study(args),
        Command::Table1(args) => cmd_table1(args),
        Command::BenchStep(args) => cmd_bench_step(args),
        Command::Compare(args) => cmd_compare(args),
        Command::CheckConfig { path } => cmd_check_config(&path),
        Command::CameraLatency {
            frames,
            config,
            latency_ms,
            frames_n,
            warm_up,
            json,
        } => cmd_camera_latency(
            &frames,
            config.as_deref(),
            latency_ms,
            frames_n,
            warm_up,
            json,
        ),
        Command::Calibrate {
            images,
            board,
            square_mm,
            free_k3,
        } => cmd_calibrate(&images, &board, square_mm, free_k3),
        Command::Inspect {
            paths,
            json,
            html,
            geojson,
            kml,
        } => {
            let opts = homeward::inspect::Options {
                paths,
                json,
                html,
                geojson,
                kml,
            };
            homeward::inspect::run(&opts, &mut io::stdout().lock()).map_err(anyhow::Error::msg)
        }
        Command::Run { config, connection } => cmd_run(&config, connection),
        Command::Plan => homeward::plan_service::serve(io::stdin().lock(), io::stdout().lock())
            .context("plan: stdin/stdout"),
    }
}

fn cmd_calibrate(images: &[PathBuf], board: &str, square_mm: f64, free_k3: bool) -> Result<()> {
    use homeward::vision::calibrate;
    let mut board = calibrate::Board::parse(board, square_mm).map_err(anyhow::Error::msg)?;
    board.free_k3 = free_k3;
    let cal = calibrate::calibrate_files(images, board).context("calibrate")?;
    for (name, why) in &cal.skipped {
        eprintln!("skipped {name}: {why}");
    }
    let mut out = io::stdout().lock();
    out.write_all(cal.to_toml().as_bytes())
        .and_then(|()| out.flush())
        .context("stdout")
}

fn config(c: &CommonStudyArgs, vertices: usize, side_m: f64) -> Result<StudyConfig> {
    let drift = match c.alpha_deg {
        Some(a) => DriftBound::from_deg(a)?,
        None => DriftBound::from_ratio(c.drift_ratio)
            .with_context(|| format!("--drift-ratio {}", c.drift_ratio))?,
    };
    let strategy = match &c.strategy {
        Some(name) => name.parse::<Strategy>()?,
        None => Strategy::DEFAULT,
    };
    if vertices < 2 {
        bail!("--vertices: {vertices}; at least 2 (goal and GPS-loss point)");
    }
    if !(side_m.is_finite() && side_m > 0.0) {
        bail!("--side-m: {side_m}; must be a positive length");
    }
    if c.graphs == 0 || c.runs == 0 {
        bail!("--graphs and --runs must be at least 1");
    }
    let drift_model = study::DriftModel::parse(&c.drift_model).with_context(|| {
        format!(
            "--drift-model: unknown {:?}; known: {}",
            c.drift_model,
            study::DriftModel::NAMES.join(", ")
        )
    })?;
    let crossing = study::CrossingRule::parse(&c.crossing).with_context(|| {
        format!(
            "--crossing: unknown {:?}; known: first, barrier",
            c.crossing
        )
    })?;
    let family = study::GraphFamily::parse(&c.family).with_context(|| {
        format!(
            "--family: unknown {:?}; known: {}",
            c.family,
            study::GraphFamily::NAMES.join(", ")
        )
    })?;
    Ok(StudyConfig {
        family,
        vertices,
        side_m,
        graphs: c.graphs,
        runs: c.runs,
        drift,
        seed: c.seed,
        strategy,
        flight: study::FlightModel {
            drift: drift_model,
            crossing,
            reloc_radius_m: Footprint::new(c.reloc_radius_m)
                .with_context(|| format!("--reloc-radius-m {}", c.reloc_radius_m))?
                .radius_m(),
        },
    })
}

fn run(
    cfg: &StudyConfig,
    threads: usize,
    label: &str,
) -> Result<(StudyReport, Vec<study::GraphResult>)> {
    let bar = if io::stderr().is_terminal() {
        let b = ProgressBar::new(cfg.graphs as u64);
        b.set_style(
            ProgressStyle::with_template(
                "{msg} [{bar:40}] {pos}/{len} graphs, {elapsed} (eta {eta})",
            )
            .unwrap_or_else(|_| ProgressStyle::default_bar())
            .progress_chars("=> "),
        );
        b.set_message(label.to_string());
        b
    } else {
        ProgressBar::hidden()
    };
    let out = study::run_study(cfg, threads, &|| bar.inc(1)).context("thread pool")?;
    bar.finish_and_clear();
    Ok(out)
}

fn print_header(out: &mut impl Write) -> io::Result<()> {
    writeln!(
        out,
        "{:<9} {:>8} {:>8} {:>7} {:>7} {:>7} {:>7} {:>7} {:>8} {:>8}",
        "strategy", "vertices", "side_m", "p50", "p95", "p99", "mean", "max", "failures", "wall_s"
    )
}

fn print_row(out: &mut impl Write, r: &StudyReport) -> io::Result<()> {
    writeln!(
        out,
        "{:<9} {:>8} {:>8} {:>7.3} {:>7.3} {:>7.3} {:>7.3} {:>7.3} {:>8} {:>8.2}",
        r.strategy, r.vertices, r.side_m, r.p50, r.p95, r.p99, r.mean, r.max, r.failures, r.wall_s
    )
}

fn cmd_study(args: StudyArgs) -> Result<()> {
    let cfg = config(&args.common, args.vertices, args.side_m)?;
    if let Some(i) = args.dump_graph {
        let pts = study::family_graph(cfg.family, cfg.seed, i, cfg.vertices, cfg.side_m);
        let (last, kf) = pts.split_last().context("empty graph")?;
        let req = serde_json::json!({
            "keyframes": kf.iter().map(|p| [p.x, p.y]).collect::<Vec<_>>(),
            "position": [last.x, last.y],
            "alpha_deg": cfg.drift.alpha_deg(),
            "strategy": cfg.strategy.name(),
        });
        println!("{req}");
        return Ok(());
    }
    if let Some(i) = args.trace_graph {
        let pts = study::family_graph(cfg.family, cfg.seed, i, cfg.vertices, cfg.side_m);
        let flights: Vec<_> = study::trace_graph(&cfg, i, args.trace_runs)
            .into_iter()
            .map(|(t, d)| serde_json::json!({"points": t.iter().map(|p| [p.x, p.y]).collect::<Vec<_>>(), "dist_m": d}))
            .collect();
        let direct_m = pts[0].dist(pts[pts.len() - 1]);
        println!(
            "{}",
            serde_json::json!({
                "graph": i, "seed": cfg.seed, "strategy": cfg.strategy.name(), "alpha_deg": cfg.drift.alpha_deg(),
                "keyframes": pts.iter().map(|p| [p.x, p.y]).collect::<Vec<_>>(), "direct_m": direct_m, "flights": flights,
            })
        );
        return Ok(());
    }
    let (report, per_graph) = run(&cfg, args.common.threads, "study")?;
    let mut out = io::stdout().lock();
    print_header(&mut out)?;
    print_row(&mut out, &report)?;
    writeln!(
        out,
        "alpha {:.4} deg, reloc radius {} m, {} graphs x {} runs, seed {}, {} threads; missed map {}, no convergence {}, fallback legs {}; legs/run {:.2}, shortcuts/run {:.2}; worst graphs {:?}",
        report.alpha_deg,
        report.reloc_radius_m,
        report.graphs,
        report.runs,
        report.seed,
        report.threads,
        report.missed_map,
        report.no_convergence,
        report.fallbacks,
        report.mean_legs,
        report.mean_shortcuts,
        report.worst_graphs
    )?;
    if let Some(path) = &args.csv {
        write_csv(path, &per_graph).with_context(|| format!("--csv {}", path.display()))?;
    }
    if args.common.json {
        writeln!(out, "{}", serde_json::to_string(&report)?)?;
    }
    Ok(())
}

fn write_csv(path: &PathBuf, rows: &[study::GraphResult]) -> io::Result<()> {
    let mut f = io::BufWriter::new(std::fs::File::create(path)?);
    writeln!(
        f,
        "graph,direct_m,ratio,ok_runs,missed_map,no_convergence,mean_legs,mean_shortcuts"
    )?;
    for g in rows {
        let ratio = g.ratio.map(|r| r.to_string()).unwrap_or_default();
        writeln!(
            f,
            "{},{},{},{},{},{},{},{}",
            g.graph,
            g.direct_m,
            ratio,
            g.ok_runs,
            g.missed_map,
            g.no_convergence,
            g.mean_legs,
            g.mean_shortcuts
        )?;
    }
    f.flush()
}

fn cmd_table1(args: Table1Args) -> Result<()> {
    let mut reports = Vec::new();
    for (i, &(n, x, ..)) in TABLE1.iter().enumerate() {
        // Each data set is its own sample: seed + set index. (The planner is scale-invariant,
        // so sets 1 and 2 with one seed would be the same graphs, scaled, with equal ratios.)
        let mut cfg = config(&args.common, n, x)?;
        cfg.seed = args.common.seed.wrapping_add(i as u64);
        let (r, _) = run(&cfg, args.common.threads, &format!("data set {}", i + 1))?;
        reports.push(r);
    }
    let mut out = io::stdout().lock();
    let first = &reports[0];
    writeln!(
        out,
        "Table 1: travel distance ratio (mean flown / direct), quantiles over {} graphs x {} runs, alpha {:.4} deg, strategy {}, drift model {}, crossing {}, reloc radius {} m, seeds {}..{}",
        first.graphs,
        first.runs,
        first.alpha_deg,
        first.strategy,
        first.drift_model,
        first.crossing,
        first.reloc_radius_m,
        first.seed,
        first.seed.wrapping_add(2)
    )?;
    writeln!(
        out,
        "{:<4} {:>8} {:>7} | {:>6} {:>6} {:>6} | {:>6} {:>6} {:>6} | {:>8} {:>7}",
        "set",
        "vertices",
        "side_m",
        "p50",
        "p95",
        "p99",
        "paper",
        "paper",
        "paper",
        "failures",
        "wall_s"
    )?;
    for (i, (r, &(_, _, p50, p95, p99))) in reports.iter().zip(TABLE1.iter()).enumerate() {
        writeln!(
            out,
            "{:<4} {:>8} {:>7} | {:>6.3} {:>6.3} {:>6.3} | {:>6.3} {:>6.3} {:>6.3} | {:>8} {:>7.2}",
            i + 1,
            r.vertices,
            r.side_m,
            r.p50,
            r.p95,
            r.p99,
            p50,
            p95,
            p99,
            r.failures,
            r.wall_s
        )?;
    }
    let total: f64 = reports.iter().map(|r| r.wall_s).sum();
    writeln!(out, "total wall time {total:.2} s")?;
    if args.common.json {
        for r in &reports {
            writeln!(out, "{}", serde_json::to_string(r)?)?;
        }
    }
    Ok(())
}

fn cmd_bench_step(args: BenchStepArgs) -> Result<()> {
    use std::time::{Duration, Instant};
    let strategy = match &args.strategy {
        Some(name) => name.parse::<Strategy>()?,
        None => Strategy::DEFAULT,
    };
    let kinds = args
        .kinds
        .iter()
        .map(|k| {
            study::BenchMap::parse(k).with_context(|| {
                format!(
                    "--kinds: unknown {k:?}; known: {}",
                    study::BenchMap::NAMES.join(", ")
                )
            })
        })
        .collect::<Result<Vec<_>>>()?;
    let drift = DriftBound::from_ratio(0.05)?;
    let mut out = io::stdout().lock();
    let request = |pts: &[homeward::planner::EnuM]| -> Result<String> {
        let (last, kf) = pts.split_last().context("empty map")?;
        Ok(serde_json::json!({
            "keyframes": kf.iter().map(|p| [p.x, p.y]).collect::<Vec<_>>(),
            "position": [last.x, last.y],
            "alpha_deg": drift.alpha_deg(),
            "strategy": strategy.name(),
        })
        .to_string())
    };
    if args.dump_request {
        // Only the request line (no table header): `homeward plan` reads it as it is.
        let kind = kinds.first().context("--kinds: none given")?;
        let n = args.vertices.first().context("--vertices: none given")?;
        writeln!(out, "{}", request(&kind.path(1, *n))?)?;
        return Ok(());
    }
    writeln!(
        out,
        "planning from the GPS-loss point (the last keyframe), alpha {:.4} deg, strategy {}, {} maps each; step: one planning step on a built map (network cached), fastest of repeats; answer: one `homeward plan` request line answered (parse, thinning, map, network, step), fastest of repeats over 20 ms",
        drift.alpha_deg(),
        strategy,
        args.maps
    )?;
    writeln!(
        out,
        "{:>9} {:>8} {:>8} {:>10} {:>10} {:>12} {:>12} {:>8}",
        "map", "vertices", "kept", "step_p50", "step_max", "answer_p50", "answer_max", "cones"
    )?;
    // Fastest of repeats until `budget` has passed (at least once): the figure least
    // disturbed by the rest of the machine.
    let fastest = |budget: Duration, f: &mut dyn FnMut() -> Result<()>| -> Result<f64> {
        let mut best = Duration::MAX;
        let begun = Instant::now();
        let mut reps = 0;
        while reps < 1 || begun.elapsed() < budget {
            let t = Instant::now();
            f()?;
            best = best.min(t.elapsed());
            reps += 1;
        }
        Ok(best.as_secs_f64() * 1e6)
    };
    for &kind in &kinds {
        for &n in &args.vertices {
            let (mut step_us, mut answer_us, mut cones, mut kept) =
                (Vec::new(), Vec::new(), Vec::new(), 0);
            for seed in 1..=args.maps as u64 {
                let pts = kind.path(seed, n);
                let line = request(&pts)?;
                let (map, _) = homeward::planner::MappedPath::thinned(pts.clone())?;
                kept = map.points().len();
                let start = map.end();
                let mut c = 0.0;
                step_us.push(fastest(Duration::from_millis(20), &mut || {
                    c = strategy.step(&map, &start, drift)?.cones_tried as f64;
                    Ok(())
                })?);
                cones.push(c);
                answer_us.push(fastest(Duration::from_millis(20), &mut || {
                    let a = homeward::plan_service::answer(&line);
                    if a.contains("\"error\"") {
                        bail!("{} map of {n} keyframes, seed {seed}: {a}", kind.name());
                    }
                    Ok(())
                })?);
            }
            for v in [&mut step_us, &mut answer_us, &mut cones] {
                v.sort_by(f64::total_cmp);
            }
            let max = |v: &[f64]| v.last().copied().unwrap_or(f64::NAN);
            let (s50, smax) = (study::quantile(&step_us, 0.5), max(&step_us));
            let (a50, amax) = (study::quantile(&answer_us, 0.5), max(&answer_us));
            let c50 = study::quantile(&cones, 0.5);
            writeln!(
                out,
                "{:>9} {n:>8} {kept:>8} {s50:>10.1} {smax:>10.1} {a50:>12.1} {amax:>12.1} {c50:>8.0}",
                kind.name()
            )?;
            if args.json {
                writeln!(
                    out,
                    "{}",
                    serde_json::json!({"map": kind.name(), "vertices": n, "kept": kept, "maps": args.maps, "step_median_us": s50, "step_max_us": smax, "answer_median_us": a50, "answer_max_us": amax, "cones_p50": c50, "strategy": strategy.name()})
                )?;
            }
        }
    }
    Ok(())
}

fn cmd_compare(args: Table1Args) -> Result<()> {
    let mut out = io::stdout().lock();
    let c = &args.common;
    writeln!(
        out,
        "Travel distance ratio, {} graphs x {} runs per data set, family {}, drift model {}, crossing {}, reloc radius {} m, seeds {}..{} (`homeward compare`)\n",
        c.graphs,
        c.runs,
        c.family,
        c.drift_model,
        c.crossing,
        c.reloc_radius_m,
        c.seed,
        c.seed.wrapping_add(2)
    )?;
    writeln!(
        out,
        "| strategy | data set | p50 | p95 | p99 | mean | max | failures | wall (s) |"
    )?;
    writeln!(out, "|---|---|---|---|---|---|---|---|---|")?;
    for name in Strategy::NAMES {
        for (i, &(n, x, p50, p95, p99)) in TABLE1.iter().enumerate() {
            let mut common = CommonStudyArgs {
                strategy: Some(name.to_string()),
                ..c.clone()
            };
            common.json = false;
            let mut cfg = config(&common, n, x)?;
            cfg.seed = c.seed.wrapping_add(i as u64);
            let (r, _) = run(&cfg, c.threads, &format!("{name} set {}", i + 1))?;
            writeln!(
                out,
                "| {name} | {} ({n} / {x} m) | {:.3} | {:.3} | {:.3} | {:.3} | {:.3} | {} | {:.1} |",
                i + 1,
                r.p50,
                r.p95,
                r.p99,
                r.mean,
                r.max,
                r.failures,
                r.wall_s
            )?;
            if name == "paper" && c.family == "random" {
                writeln!(
                    out,
                    "| (paper's Table 1) | {} | {p50:.3} | {p95:.3} | {p99:.3} | | | | |",
                    i + 1
                )?;
            }
        }
    }
    Ok(())
}

/// `check-config`: three stages, each only if the one before passed: the file (a regular
/// file, not too big), the configuration itself (parse and ranges), and the machine (state
/// directory writable, link host resolvable, serial device present).
fn cmd_camera_latency(
    frames: &str,
    config: Option<&std::path::Path>,
    latency_ms: Option<f64>,
    frames_n: usize,
    warm_up: usize,
    json: bool,
) -> Result<()> {
    use homeward::vision::{latency, source::FrameAddress};
    let camera = match config {
        Some(path) => load_config(path)?.vision_config().camera,
        None => homeward::vision::config::CameraConfig::sitl_default(),
    };
    let latency_ms = latency_ms.unwrap_or(camera.latency_ms);
    if !(latency_ms.is_finite() && (0.0..=1000.0).contains(&latency_ms)) {
        bail!("--latency-ms {latency_ms}: must be within 0-1000 ms");
    }
    if frames_n == 0 {
        bail!("--frames-n: at least 1");
    }
    let address = FrameAddress::parse(frames).with_context(|| format!("--frames {frames:?}"))?;
    let (epoch, epoch_ns) = (std::time::Instant::now(), latency::monotonic_ns());
    let lat = std::time::Duration::from_secs_f64(latency_ms / 1000.0);
    let mut source = address
        .open(epoch, (camera.width_px, camera.height_px), lat)
        .with_context(|| format!("--frames {frames:?}"))?;
    let r = latency::measure(source.as_mut(), epoch_ns, lat, frames_n, warm_up)
        .with_context(|| format!("--frames {frames:?}"))?;
    let mut out = io::stdout().lock();
    if json {
        serde_json::to_writer(&mut out, &r).context("stdout")?;
        writeln!(out).context("stdout")?;
    } else {
        writeln!(
            out,
            "{} frames ({} without a time strip, {} skipped by the source)\n\
             delivery (exposure to read): p50 {:.1} ms, p95 {:.1} ms, max {:.1} ms\n\
             stamp error with latency_ms = {:.1}: p50 {:+.1} ms, |p95| {:.1} ms, |max| {:.1} ms\n\
             suggested [vision.camera] latency_ms = {:.0}",
            r.frames,
            r.frames_without_strip,
            r.frames_skipped,
            r.delivery_ms_p50,
            r.delivery_ms_p95,
            r.delivery_ms_max,
            r.latency_ms,
            r.stamp_error_ms_p50,
            r.stamp_error_ms_abs_p95,
            r.stamp_error_ms_abs_max,
            r.delivery_ms_p50
        )
        .context("stdout")?;
    }
    Ok(())
}

fn cmd_check_config(path: &std::path::Path) -> Result<()> {
    let text = homeward::daemon::config::read_file(path).map_err(anyhow::Error::msg)?;
    let errors = match homeward::daemon::config::parse(&text) {
        Ok(cfg) => cfg.check_machine(),
        Err(errors) => errors,
    };
    if errors.is_empty() {
        println!("{}: ok", path.display());
        return Ok(());
    }
    for e in &errors {
        eprintln!("{}: {e}", path.display());
    }
    bail!("{}: {} problem(s)", path.display(), errors.len())
}

/// A daemon configuration file, read and validated; every problem in the error.
fn load_config(path: &std::path::Path) -> Result<homeward::daemon::config::Config> {
    let text = homeward::daemon::config::read_file(path).map_err(anyhow::Error::msg)?;
    homeward::daemon::config::parse(&text).map_err(|errors| {
        anyhow::anyhow!(
            "{}: {}",
            path.display(),
            errors
                .iter()
                .map(ToString::to_string)
                .collect::<Vec<_>>()
                .join("; ")
        )
    })
}

fn cmd_run(path: &std::path::Path, connection: Option<String>) -> Result<()> {
    let mut cfg = load_config(path)?;
    if let Some(c) = connection {
        cfg.link.connection = c;
        let errors = cfg.validate();
        if !errors.is_empty() {
            bail!(
                "--connection: {}",
                errors
                    .iter()
                    .map(ToString::to_string)
                    .collect::<Vec<_>>()
                    .join("; ")
            );
        }
    }
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .context("tokio runtime")?;
    rt.block_on(homeward::daemon::run::run(cfg))
}
