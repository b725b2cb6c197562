//! `homeward inspect`: a flight record read back (`docs/inspect.md`).
//!
//! # Layout
//! * [`read`]: the record folder, read as far as it is readable (nothing panics on any
//!   input).
//! * [`summary`]: what happened (takeover, legs, fixes, arrival), as a terminal summary and
//!   as one JSON object; several flights as a table.
//! * [`export`]: GeoJSON and KML (WGS84) for GIS tools, QGroundControl and Google Earth.
//! * [`html`]: one self-contained offline HTML report (inline SVG map, timeline, plots).

pub mod export;
pub mod html;
pub mod read;
pub mod summary;

pub use read::{Record, read};
pub use summary::{Summary, summarize};

use std::io::Write;
use std::path::PathBuf;

/// What `homeward inspect` is asked for.
#[derive(Debug, Clone, Default)]
pub struct Options {
    /// Flight folders or state directories (several: a comparison table too).
    pub paths: Vec<PathBuf>,
    /// Print one JSON object per flight instead of the terminal summary.
    pub json: bool,
    /// Write the HTML report here (the first flight).
    pub html: Option<PathBuf>,
    /// Write GeoJSON here (the first flight).
    pub geojson: Option<PathBuf>,
    /// Write KML here (the first flight).
    pub kml: Option<PathBuf>,
}

fn write_file(path: &std::path::Path, text: &str) -> Result<(), String> {
    std::fs::write(path, text).map_err(|e| format!("{}: {e}", path.display()))
}

/// Runs `homeward inspect`: summaries on `out`, files as asked. An unreadable path is an
/// error naming it; a readable but damaged record is summarized with notes.
pub fn run(opts: &Options, out: &mut impl Write) -> Result<(), String> {
    let mut summaries = Vec::new();
    let mut first: Option<Record> = None;
    for p in &opts.paths {
        let r = read(p)?;
        summaries.push(summarize(&r));
        if first.is_none() {
            first = Some(r);
        }
    }
    let (Some(r), Some(s)) = (first.as_ref(), summaries.first()) else {
        return Err("no flight record given".into());
    };
    let w = |out: &mut dyn Write, t: &str| out.write_all(t.as_bytes()).map_err(|e| e.to_string());
    if opts.json {
        for s in &summaries {
            w(out, &format!("{}\n", s.json()))?;
        }
    } else {
        for s in &summaries {
            w(out, &s.text())?;
            w(out, "\n")?;
        }
        if summaries.len() > 1 {
            w(out, &summary::compare(&summaries))?;
        }
    }
    if opts.html.is_some() || opts.geojson.is_some() || opts.kml.is_some() {
        let l = export::layers(r, s);
        if let Some(p) = &opts.html {
            write_file(p, &html::report(r, s, &l))?;
        }
        if let Some(p) = &opts.geojson {
            write_file(p, &export::geojson(&l)?)?;
        }
        if let Some(p) = &opts.kml {
            write_file(p, &export::kml(&l)?)?;
        }
    }
    Ok(())
}
