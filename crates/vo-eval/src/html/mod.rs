//! `vo report RUN --html` (issue 19): one self-contained HTML page about a training run — its
//! configuration and how it differs from the paper's, loss and learning-rate curves (linear
//! and log), validation snippet ATE (docs/protocols.md §7), the training image strips,
//! trajectories against ground truth and the constant-velocity baseline with the devkit's drift
//! figures, the results tables, and the timing. Everything is inline (SVG, PNG data URIs, CSS,
//! one small self-check script): the page opens with no network.
//!
//! - `data`: what is read from the run directory.
//! - `markup`: escaping, base64, tables, the CSS and the self-check script.
//! - `sections`: one function per section of the page.

pub mod data;
pub mod markup;
pub mod sections;

use std::path::{Path, PathBuf};

use serde_json::Value;

use crate::summary::{ReportError, RunReport};

/// How many of the latest image strips the page embeds (the rest are listed by name).
pub const STRIPS_EMBEDDED: usize = 3;

/// Why the page could not be built.
#[derive(Debug, thiserror::Error)]
pub enum HtmlError {
    /// A run file or report could not be read.
    #[error(transparent)]
    Report(#[from] ReportError),
    /// validation.csv is malformed.
    #[error("{}: {source}", path.display())]
    Validation {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        source: crate::validation::ValidationRowError,
    },
    /// A file could not be read.
    #[error("cannot read {}: {source}", path.display())]
    Read {
        /// The file.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// Saved trajectories could not be read or drawn.
    #[error("{}: {source}", path.display())]
    Trajectories {
        /// The eval folder.
        path: PathBuf,
        /// What failed.
        source: Box<crate::EvalError>,
    },
    /// A figure could not be drawn.
    #[error(transparent)]
    Plot(#[from] crate::plot::PlotError),
}

/// What the page is made from.
#[derive(Debug, Clone)]
pub struct PageInput<'a> {
    /// The page's heading.
    pub title: String,
    /// The training run directory (config.json, metrics.csv; validation.csv, images/, eval/
    /// when present).
    pub run_dir: &'a Path,
    /// The `paper` preset's configuration as JSON (the CLI passes it: vo-train is above).
    pub paper: &'a Value,
    /// The run's results as `vo report` reads them (its pose and depth reports).
    pub report: &'a RunReport,
}

/// The whole page as one HTML string.
pub fn build_page(input: &PageInput) -> Result<String, HtmlError> {
    let run = input.run_dir;
    let cfg_path = run.join(crate::CONFIG_FILE);
    let cfg = crate::summary::input::read_json(&cfg_path)?;
    let metrics = data::read_metrics_table(&run.join("metrics.csv"))?;
    let mut body = String::new();
    body.push_str(&sections::header(input, &metrics));
    body.push_str(&sections::config(&cfg, input.paper));
    body.push_str(&sections::training(&metrics)?);
    body.push_str(&sections::validation(&run.join("validation.csv"))?);
    body.push_str(&sections::images(run)?);
    body.push_str(&sections::trajectories(run)?);
    body.push_str(&sections::results(input.report));
    body.push_str(&sections::timing(&metrics)?);
    Ok(format!(
        "<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">\
         <meta name=\"viewport\" content=\"width=device-width, initial-scale=1\">\
         <title>{}</title><style>{}</style><script>{}</script></head>\n<body>\n{body}</body></html>\n",
        markup::escape(&input.title),
        markup::CSS,
        markup::SELF_CHECK_JS
    ))
}

#[cfg(test)]
mod tests;
