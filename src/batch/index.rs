//! DIR/index.html: one row per target (thumbnail, status, chi², dust) linking to
//! each target's report.html. Thumbnails are inlined, so the page is one file; the
//! links are relative, so the batch folder can be moved or copied whole.

use super::{State, Status};
use crate::fit::report::{CSS, REPORT_HTML, THUMB_PNG, escape};
use crate::io::atomic;
use anyhow::{Context, Result};
use std::path::Path;

pub const INDEX_FILE: &str = "index.html";

fn class(s: State) -> &'static str {
    match s {
        State::Done => "good",
        State::Poor => "poor",
        State::Failed => "poor",
        _ => "fair",
    }
}

/// The page for `rows`, reading each target's thumbnail from `dir`.
pub fn html(dir: &Path, rows: &[Status]) -> String {
    let mut body = String::new();
    for r in rows {
        let tdir = dir.join(&r.name);
        let thumb = std::fs::read(tdir.join(THUMB_PNG))
            .ok()
            .map(|b| {
                format!(
                    "<img src=\"data:image/png;base64,{}\" alt=\"target and fit of {}\" width=\"196\" height=\"96\">",
                    crate::fit::figure::base64(&b),
                    escape(&r.name)
                )
            })
            .unwrap_or_else(|| "—".into());
        let report = tdir.join(REPORT_HTML).exists();
        let name = if report {
            format!(
                "<a href=\"{}/{REPORT_HTML}\">{}</a>",
                escape(&r.name),
                escape(&r.name)
            )
        } else {
            escape(&r.name)
        };
        let num = |v: Option<f64>, f: &dyn Fn(f64) -> String| v.map(f).unwrap_or_default();
        body += &format!(
            "<tr><td>{thumb}</td><td>{name}</td><td class=\"{}\">{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{:.1}</td><td>{}</td></tr>\n",
            class(r.status),
            r.status.name(),
            num(r.chi2_per_pixel, &|v| format!("{v:.3}")),
            num(r.masked_share, &|v| format!("{:.1}%", 100.0 * v)),
            num(r.extinction_area, &|v| format!("{v:.3e}")),
            num(r.mass_msun, &|v| format!("{v:.3e}")),
            r.seconds,
            escape(&r.reason),
        );
    }
    let count = |s: State| rows.iter().filter(|r| r.status == s).count();
    format!(
        r#"<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>nebula3d batch: {dir}</title>
<link rel="icon" href="data:,"><style>{CSS}</style></head><body>
<h1>nebula3d batch</h1>
<p><code>{dir}</code>: {n} targets, {done} done, {poor} poor, {failed} failed, {other} not ended. Thumbnails: prepared target (left) and fitted front view (right), same stretch, masked pixels magenta.</p>
<table>
<tr><th>target and fit</th><th>target (report)</th><th>status</th><th>chi² per pixel</th><th>masked</th><th>κ·M (length unit²)</th><th>mass (M☉)</th><th>time (s)</th><th>reason</th></tr>
{body}</table>
</body></html>
"#,
        dir = escape(&dir.display().to_string()),
        n = rows.len(),
        done = count(State::Done),
        poor = count(State::Poor),
        failed = count(State::Failed),
        other = rows.iter().filter(|r| !r.status.ended()).count(),
    )
}

pub fn write(dir: &Path, rows: &[Status]) -> Result<()> {
    let path = dir.join(INDEX_FILE);
    atomic::write_bytes(&path, html(dir, rows).as_bytes())
        .with_context(|| format!("{}: cannot write", path.display()))
}
