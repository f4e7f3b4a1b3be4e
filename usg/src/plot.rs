//! `usg plot`: a recorded episode drawn like the paper's Figs. 8 and 9.

use anyhow::{Context, Result, anyhow, bail};
use plotters::prelude::*;
use std::path::Path;
use usg_sim::record::{Recording, VehicleState};

/// Reads and checks a recording; a malformed one is refused with what is wrong.
pub fn load_recording(path: &Path) -> Result<Recording> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    let rec: Recording = serde_json::from_str(&text)
        .with_context(|| format!("{} is not a usg recording", path.display()))?;
    check(&rec).with_context(|| format!("{} is not a usable recording", path.display()))?;
    Ok(rec)
}

fn check(rec: &Recording) -> Result<()> {
    let positive = |v: f64| v.is_finite() && v > 0.0;
    if !(positive(rec.arena.width) && positive(rec.arena.height)) {
        bail!(
            "arena must have a positive finite width and height, got {} × {}",
            rec.arena.width,
            rec.arena.height
        );
    }
    let Some(first) = rec.steps.first() else {
        bail!("`steps` is empty");
    };
    let (nu, ng) = (first.uavs.len(), first.ugvs.len());
    if nu == 0 || ng == 0 {
        bail!("step 0 has {nu} UAVs and {ng} UGVs; both must be at least 1");
    }
    for (k, s) in rec.steps.iter().enumerate() {
        if s.uavs.len() != nu || s.ugvs.len() != ng || s.locked.len() != ng {
            bail!(
                "step {k} has {} UAVs, {} UGVs and {} lock flags; step 0 has {nu}, {ng} and {ng}",
                s.uavs.len(),
                s.ugvs.len(),
                s.locked.len()
            );
        }
        let finite = |v: &VehicleState| v.x.is_finite() && v.y.is_finite();
        if !s.t.is_finite() || !s.uavs.iter().chain(&s.ugvs).all(finite) {
            bail!("step {k} holds a non-finite time or position");
        }
    }
    Ok(())
}

fn uav_colour(i: usize) -> RGBColor {
    const C: [RGBColor; 8] = [
        RGBColor(31, 119, 180),
        RGBColor(44, 160, 44),
        RGBColor(148, 103, 189),
        RGBColor(23, 190, 207),
        RGBColor(140, 86, 75),
        RGBColor(127, 127, 127),
        RGBColor(188, 189, 34),
        RGBColor(0, 0, 128),
    ];
    C[i % C.len()]
}

fn ugv_colour(j: usize) -> RGBColor {
    const C: [RGBColor; 4] = [
        RGBColor(214, 39, 40),
        RGBColor(255, 127, 14),
        RGBColor(227, 119, 194),
        RGBColor(128, 0, 0),
    ];
    C[j % C.len()]
}

type Chart<'a> = ChartContext<
    'a,
    BitMapBackend<'a>,
    Cartesian2d<plotters::coord::types::RangedCoordf64, plotters::coord::types::RangedCoordf64>,
>;

/// One vehicle's track with its legend entry, and a start marker at its first point.
fn draw_track<'a>(
    chart: &mut Chart<'a>,
    track: Vec<(f64, f64)>,
    colour: RGBColor,
    width: u32,
    label: &str,
    start: impl Fn((f64, f64)) -> DynElement<'static, BitMapBackend<'a>, (f64, f64)>,
) -> Result<(), DrawingAreaErrorKind<<BitMapBackend<'a> as DrawingBackend>::ErrorType>> {
    let first = track[0];
    chart
        .draw_series(LineSeries::new(track, colour.stroke_width(width)))?
        .label(label)
        .legend(move |(x, y)| {
            PathElement::new(vec![(x, y), (x + 20, y)], colour.stroke_width(width + 1))
        });
    chart.draw_series(std::iter::once(start(first)))?;
    Ok(())
}

fn title_lines(title: &str, width: u32) -> Vec<String> {
    let font = ("sans-serif", 20).into_font();
    wrap_to_width(title, (width - 40) as f64, |t| {
        font.box_size(t)
            .map_or(t.len() as f64 * 12.0, |(w, _)| w as f64)
    })
}

/// The height of the band [`titled`] draws `title` in, on an image `width` wide.
pub fn title_height(title: &str, width: u32) -> u32 {
    16 + 26 * title_lines(title, width).len() as u32
}

/// Draws `title`, wrapped to the image's `width`, in a band at the top of `root`; returns
/// the area below it.
pub fn titled<DB: DrawingBackend>(
    root: &DrawingArea<DB, plotters::coord::Shift>,
    title: &str,
    width: u32,
) -> Result<DrawingArea<DB, plotters::coord::Shift>> {
    let (top, body) = root.split_vertically(title_height(title, width));
    let style = TextStyle::from(("sans-serif", 20).into_font()).pos(
        plotters::style::text_anchor::Pos::new(
            plotters::style::text_anchor::HPos::Center,
            plotters::style::text_anchor::VPos::Top,
        ),
    );
    for (k, l) in title_lines(title, width).iter().enumerate() {
        top.draw_text(l, &style, (width as i32 / 2, 10 + 26 * k as i32))
            .map_err(|e| anyhow!("drawing the title: {e}"))?;
    }
    Ok(body)
}

/// Splits `text` at spaces into lines no wider than `max` as `measure` gives widths (a
/// word wider than `max` gets a line of its own).
pub fn wrap_to_width(text: &str, max: f64, measure: impl Fn(&str) -> f64) -> Vec<String> {
    let mut lines: Vec<String> = Vec::new();
    let mut line = String::new();
    for word in text.split(' ').filter(|w| !w.is_empty()) {
        let candidate = if line.is_empty() {
            word.to_string()
        } else {
            format!("{line} {word}")
        };
        if line.is_empty() || measure(&candidate) <= max {
            line = candidate;
        } else {
            lines.push(std::mem::replace(&mut line, word.to_string()));
        }
    }
    if !line.is_empty() {
        lines.push(line);
    }
    lines
}

/// Where the recording's locks happened: each UGV's lock onsets, and every UGV's place at
/// each simultaneous lock event (the step nearest its time).
fn lock_points(rec: &Recording) -> (Vec<(f64, f64)>, Vec<(f64, f64)>) {
    let mut onsets = Vec::new();
    for k in 1..rec.steps.len() {
        for (j, g) in rec.steps[k].ugvs.iter().enumerate() {
            if rec.steps[k].locked[j] && !rec.steps[k - 1].locked[j] {
                onsets.push((g.x, g.y));
            }
        }
    }
    let mut events = Vec::new();
    for &t in &rec.lock_events {
        if let Some(s) = rec
            .steps
            .iter()
            .min_by(|a, b| (a.t - t).abs().total_cmp(&(b.t - t).abs()))
        {
            events.extend(s.ugvs.iter().map(|g| (g.x, g.y)));
        }
    }
    (onsets, events)
}

/// Draws every track in its own colour (UAVs thin, cool colours; UGVs thick, warm), start
/// points (UAV circle, UGV triangle), every UGV lock onset (small black ring) and every
/// simultaneous lock event (black cross at each UGV), with a legend and axes in metres.
pub fn draw(rec: &Recording, out: &Path) -> Result<()> {
    check(rec)?;
    // Registering twice fails harmlessly; the first registration stays.
    let _ =
        plotters::style::register_font("sans-serif", FontStyle::Normal, dejavu::sans::regular());
    let (w, h) = (rec.arena.width, rec.arena.height);
    let side = 1000u32;
    let width = side + 70;
    let n_events = rec.lock_events.len();
    let title = format!(
        "{}, seed {}: UAV {} vs UGV {} — {} ({} simultaneous lock{})",
        rec.scenario,
        rec.seed,
        rec.uav_policy,
        rec.ugv_policy,
        if rec.win { "UAVs win" } else { "UGVs escape" },
        n_events,
        if n_events == 1 { "" } else { "s" }
    );
    // The title on as many lines as it needs to fit the image (policy labels name files).
    let title_h = title_height(&title, width);
    let px_h = ((side as f64) * (h / w)).clamp(400.0, 2000.0) as u32 + 60 + title_h;
    let root = BitMapBackend::new(out, (width, px_h)).into_drawing_area();
    let e = |e: DrawingAreaErrorKind<_>| anyhow!("drawing {}: {e}", out.display());
    root.fill(&WHITE).map_err(e)?;
    let body = titled(&root, &title, width)?;
    let mut chart = ChartBuilder::on(&body)
        .margin(15)
        .x_label_area_size(45)
        .y_label_area_size(55)
        .build_cartesian_2d(0.0..w, 0.0..h)
        .map_err(e)?;
    chart
        .configure_mesh()
        .x_desc("x (m)")
        .y_desc("y (m)")
        .label_style(("sans-serif", 15))
        .draw()
        .map_err(e)?;

    let nu = rec.steps[0].uavs.len();
    let ng = rec.steps[0].ugvs.len();
    for i in 0..nu {
        let track: Vec<(f64, f64)> = rec
            .steps
            .iter()
            .map(|s| (s.uavs[i].x, s.uavs[i].y))
            .collect();
        let c = uav_colour(i);
        let label = format!("UAV {}", i + 1);
        draw_track(&mut chart, track, c, 1, &label, |p| {
            Circle::new(p, 5, c.filled()).into_dyn()
        })
        .map_err(e)?;
    }
    for j in 0..ng {
        let track: Vec<(f64, f64)> = rec
            .steps
            .iter()
            .map(|s| (s.ugvs[j].x, s.ugvs[j].y))
            .collect();
        let c = ugv_colour(j);
        let label = format!("UGV {}", j + 1);
        draw_track(&mut chart, track, c, 3, &label, |p| {
            TriangleMarker::new(p, 8, c.filled()).into_dyn()
        })
        .map_err(e)?;
    }
    let (onsets, events) = lock_points(rec);
    chart
        .draw_series(
            onsets
                .iter()
                .map(|&p| Circle::new(p, 4, BLACK.stroke_width(1))),
        )
        .map_err(e)?
        .label("UGV lock onset")
        .legend(|(x, y)| Circle::new((x + 10, y), 4, BLACK.stroke_width(1)));
    chart
        .draw_series(
            events
                .iter()
                .map(|&p| Cross::new(p, 9, BLACK.stroke_width(3))),
        )
        .map_err(e)?
        .label("simultaneous lock")
        .legend(|(x, y)| Cross::new((x + 10, y), 6, BLACK.stroke_width(3)));
    chart
        .draw_series(std::iter::once(Circle::new(
            (-100.0, -100.0),
            0,
            WHITE.filled(),
        )))
        .map_err(e)?
        .label("start: ● UAV  ▲ UGV")
        .legend(|(x, y)| Circle::new((x + 10, y), 0, WHITE.filled()));
    chart
        .configure_series_labels()
        .label_font(("sans-serif", 14))
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .position(SeriesLabelPosition::UpperRight)
        .draw()
        .map_err(e)?;
    root.present().map_err(e)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::wrap_to_width;

    #[test]
    fn a_long_title_wraps_within_the_width_and_keeps_every_word() {
        let title = "scenario-1, seed 7: UAV pdrm-maddpg@runs/exp/AA-s1-pdrm-0/checkpoint.usgc v65351 (1307002 updates) vs UGV il-ddpg@runs/exp/AA-s1-pdrm-0/checkpoint.usgc v65351 (166470 updates) — UAVs win (3 simultaneous locks)";
        let measure = |t: &str| t.chars().count() as f64 * 10.0;
        let lines = wrap_to_width(title, 600.0, measure);
        assert!(lines.len() >= 3, "{lines:?}");
        for l in &lines {
            assert!(measure(l) <= 600.0 || !l.contains(' '), "too wide: {l}");
        }
        assert_eq!(lines.join(" "), title);
        assert_eq!(wrap_to_width("short", 600.0, measure), vec!["short"]);
    }
}
