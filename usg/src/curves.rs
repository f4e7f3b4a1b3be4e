//! `usg curves`: average episode reward against training episode, one line per algorithm
//! (the mean over its runs) with the band between the lowest and highest run, like the
//! paper's Figs. 10 and 13. Reads each run's `episodes.csv`.

use anyhow::{Context, Result, anyhow, bail};
use plotters::prelude::*;
use std::path::{Path, PathBuf};

/// One line of the figure: a label and the run folders it averages.
#[derive(Clone, Debug)]
pub struct Group {
    pub label: String,
    pub runs: Vec<PathBuf>,
}

impl std::str::FromStr for Group {
    type Err = String;
    /// `LABEL=DIR[,DIR…]`
    fn from_str(s: &str) -> Result<Self, String> {
        let (label, dirs) = s
            .split_once('=')
            .ok_or_else(|| format!("`{s}`: expected LABEL=DIR[,DIR…]"))?;
        let runs: Vec<PathBuf> = dirs
            .split(',')
            .filter(|d| !d.is_empty())
            .map(PathBuf::from)
            .collect();
        if label.is_empty() || runs.is_empty() {
            return Err(format!("`{s}`: expected LABEL=DIR[,DIR…]"));
        }
        Ok(Group {
            label: label.into(),
            runs,
        })
    }
}

/// `--where COLUMN=VALUE` as (column, value); none without one.
pub fn parse_where(w: Option<&str>) -> Result<Option<(&str, f64)>> {
    let Some(w) = w else {
        return Ok(None);
    };
    let (c, v) = w
        .split_once('=')
        .with_context(|| format!("--where `{w}`: expected COLUMN=VALUE"))?;
    let v: f64 = v
        .parse()
        .with_context(|| format!("--where `{w}`: `{v}` is not a number"))?;
    Ok(Some((c, v)))
}

/// The `column` of a run's episodes.csv, in episode order; empty cells are skipped, and
/// with `only = Some((col, value))` so are the rows whose `col` is not `value`.
pub fn read_column(
    run: &Path,
    file: &str,
    column: &str,
    only: Option<(&str, f64)>,
) -> Result<Vec<f64>> {
    let path = run.join(file);
    let text =
        std::fs::read_to_string(&path).with_context(|| format!("reading {}", path.display()))?;
    let mut lines = text.lines();
    let header = lines
        .next()
        .ok_or_else(|| anyhow!("{} is empty", path.display()))?;
    let k = header.split(',').position(|c| c == column).ok_or_else(|| {
        anyhow!(
            "{} has no column `{column}` (it has {header})",
            path.display()
        )
    })?;
    let filter = match only {
        Some((col, v)) => Some((
            header
                .split(',')
                .position(|c| c == col)
                .ok_or_else(|| anyhow!("{} has no column `{col}`", path.display()))?,
            v,
        )),
        None => None,
    };
    let mut out = Vec::new();
    for (n, line) in lines.enumerate() {
        if let Some((fk, fv)) = filter {
            let keep = line
                .split(',')
                .nth(fk)
                .and_then(|c| c.parse::<f64>().ok())
                .is_some_and(|x| x == fv);
            if !keep {
                continue;
            }
        }
        let cell = line.split(',').nth(k).unwrap_or("");
        if cell.is_empty() {
            continue;
        }
        let v: f64 = cell.parse().with_context(|| {
            format!(
                "{} line {}: `{cell}` is not a number",
                path.display(),
                n + 2
            )
        })?;
        out.push(v);
    }
    Ok(out)
}

/// Trailing moving average over `w` values.
fn smooth(v: &[f64], w: usize) -> Vec<f64> {
    let mut out = Vec::with_capacity(v.len());
    let mut sum = 0.0;
    for i in 0..v.len() {
        sum += v[i];
        if i >= w {
            sum -= v[i - w];
        }
        out.push(sum / (i + 1).min(w) as f64);
    }
    out
}

/// `usg curves`' arguments.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// `LABEL=DIR[,DIR…]`: one line, averaging these `usg train` output folders.
    #[arg(long = "group", required = true)]
    pub groups: Vec<Group>,
    /// Column of episodes.csv to draw.
    #[arg(long, default_value = "episode_reward")]
    pub column: String,
    /// Only the episodes whose COLUMN is VALUE (e.g. `scripted_ugvs=1`: those played
    /// against the scripted evader).
    #[arg(long = "where")]
    pub only: Option<String>,
    /// Moving-average window, rows.
    #[arg(long, default_value_t = 20)]
    pub window: usize,
    /// The CSV file of each run folder to read.
    #[arg(long, default_value = "episodes.csv")]
    pub file: String,
    /// Row k is drawn at x = (k + 1) × X_STEP.
    #[arg(long, default_value_t = 1.0)]
    pub x_step: f64,
    /// Default: "training episode" for episodes.csv, "UAV updates" for validation.csv.
    #[arg(long)]
    pub x_label: Option<String>,
    /// Default: "average episode reward" for episodes.csv's reward, otherwise the
    /// column, the file and the window.
    #[arg(long)]
    pub title: Option<String>,
    #[arg(long)]
    pub out: PathBuf,
}

/// `usg curves`: draws the figure of `a` and says where it went.
pub fn command(a: &Args) -> Result<()> {
    let (default_title, default_x) = default_labels(&a.file, &a.column, a.window);
    let title = a.title.clone().unwrap_or(default_title);
    let x_label = a.x_label.clone().unwrap_or(default_x);
    let src = Source {
        file: &a.file,
        column: &a.column,
        only: parse_where(a.only.as_deref())?,
        x_step: a.x_step,
        x_label: &x_label,
    };
    draw(&a.groups, &src, a.window, &title, &a.out)?;
    println!("wrote {}", a.out.display());
    Ok(())
}

/// The title and x-axis label a figure gets when the command names none: the paper's
/// "average episode reward against training episode" for the episode log's reward, and
/// otherwise the column, the file and the smoothing, with the x axis of validation.csv
/// (a row per evaluation, every `eval_every` UAV updates) as updates.
pub fn default_labels(file: &str, column: &str, window: usize) -> (String, String) {
    let x = match file {
        "episodes.csv" => "training episode".to_string(),
        "validation.csv" => "UAV updates".to_string(),
        _ => format!("row of {file}"),
    };
    let title = if file == "episodes.csv" && column == "episode_reward" {
        "average episode reward".to_string()
    } else if window > 1 {
        format!("{column} in {file} ({window}-row mean)")
    } else {
        format!("{column} in {file}")
    };
    (title, x)
}

/// What the figure reads and how its x axis is labelled.
pub struct Source<'a> {
    /// CSV file in each run folder (`episodes.csv`).
    pub file: &'a str,
    pub column: &'a str,
    pub only: Option<(&'a str, f64)>,
    /// Row k is drawn at x = (k + 1) · `x_step`.
    pub x_step: f64,
    pub x_label: &'a str,
}

pub fn draw(groups: &[Group], src: &Source, window: usize, title: &str, out: &Path) -> Result<()> {
    let (column, only) = (src.column, src.only);
    if groups.is_empty() {
        bail!("give at least one --group LABEL=DIR[,DIR…]");
    }
    let _ =
        plotters::style::register_font("sans-serif", FontStyle::Normal, dejavu::sans::regular());
    // Per group: per episode, the mean, min and max over its runs of the smoothed value.
    let mut lines = Vec::new();
    for g in groups {
        let runs: Vec<Vec<f64>> = g
            .runs
            .iter()
            .map(|r| read_column(r, src.file, column, only).map(|v| smooth(&v, window.max(1))))
            .collect::<Result<_>>()?;
        let len = runs.iter().map(|r| r.len()).min().unwrap_or(0);
        if len == 0 {
            bail!("group `{}` has a run with no episodes", g.label);
        }
        let pts: Vec<(f64, f64, f64, f64)> = (0..len)
            .map(|k| {
                let vals: Vec<f64> = runs.iter().map(|r| r[k]).collect();
                let mean = vals.iter().sum::<f64>() / vals.len() as f64;
                let lo = vals.iter().copied().fold(f64::INFINITY, f64::min);
                let hi = vals.iter().copied().fold(f64::NEG_INFINITY, f64::max);
                ((k + 1) as f64 * src.x_step, mean, lo, hi)
            })
            .collect();
        lines.push((g, pts));
    }
    let x_max = lines.iter().map(|(_, p)| p.len()).max().unwrap_or(1) as f64 * src.x_step;
    let y_lo = lines
        .iter()
        .flat_map(|(_, p)| p.iter().map(|x| x.2))
        .fold(f64::INFINITY, f64::min);
    let y_hi = lines
        .iter()
        .flat_map(|(_, p)| p.iter().map(|x| x.3))
        .fold(f64::NEG_INFINITY, f64::max);
    let pad = ((y_hi - y_lo) * 0.05).max(1e-6);
    let root = BitMapBackend::new(out, (1000, 620)).into_drawing_area();
    let e = |e: DrawingAreaErrorKind<_>| anyhow!("drawing {}: {e}", out.display());
    root.fill(&WHITE).map_err(e)?;
    let mut chart = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 22))
        .margin(15)
        .x_label_area_size(45)
        .y_label_area_size(70)
        .build_cartesian_2d(
            src.x_step..x_max.max(2.0 * src.x_step),
            (y_lo - pad)..(y_hi + pad),
        )
        .map_err(e)?;
    chart
        .configure_mesh()
        .x_desc(match only {
            Some((c, v)) => format!("{} (those with {c} = {v})", src.x_label),
            None => src.x_label.to_string(),
        })
        .y_desc(if window > 1 {
            format!("{column} (moving average of {window})")
        } else {
            column.to_string()
        })
        .label_style(("sans-serif", 15))
        .draw()
        .map_err(e)?;
    for (i, (g, pts)) in lines.iter().enumerate() {
        let c = colour(i);
        let mut band: Vec<(f64, f64)> = pts.iter().map(|p| (p.0, p.3)).collect();
        band.extend(pts.iter().rev().map(|p| (p.0, p.2)));
        chart
            .draw_series(std::iter::once(Polygon::new(band, c.mix(0.18).filled())))
            .map_err(e)?;
        chart
            .draw_series(LineSeries::new(
                pts.iter().map(|p| (p.0, p.1)),
                c.stroke_width(2),
            ))
            .map_err(e)?
            .label(match g.runs.len() {
                1 => format!("{} (one run)", g.label),
                n => format!("{} (mean of {n} runs; band: min–max)", g.label),
            })
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], c.stroke_width(2)));
    }
    chart
        .configure_series_labels()
        .label_font(("sans-serif", 15))
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .position(SeriesLabelPosition::LowerRight)
        .draw()
        .map_err(e)?;
    root.present().map_err(e)?;
    Ok(())
}

/// The colour of the k-th group, the same in every group figure (`usg curves`, `usg
/// compare`), so an algorithm keeps its colour from one figure to the next.
pub(crate) fn colour(k: usize) -> RGBColor {
    const C: [RGBColor; 6] = [
        RGBColor(31, 119, 180),
        RGBColor(255, 127, 14),
        RGBColor(44, 160, 44),
        RGBColor(214, 39, 40),
        RGBColor(148, 103, 189),
        RGBColor(140, 86, 75),
    ];
    C[k % C.len()]
}

#[cfg(test)]
mod tests {
    use super::default_labels;

    #[test]
    fn a_validation_figure_is_not_labelled_as_the_reward_curve() {
        assert_eq!(
            default_labels("episodes.csv", "episode_reward", 20),
            (
                "average episode reward".to_string(),
                "training episode".to_string()
            )
        );
        let (title, x) = default_labels("validation.csv", "win_scripted", 1);
        assert_eq!(title, "win_scripted in validation.csv");
        assert_eq!(x, "UAV updates");
        assert_eq!(
            default_labels("episodes.csv", "r_team_lock", 5).0,
            "r_team_lock in episodes.csv (5-row mean)"
        );
    }
}
