//! Learning-curve output of a sim-bridge run: the per-episode metrics CSV (the same columns as
//! the report's `metrics_gp_td_mpc_<METHOD>_<SEED>.csv`, so both load the same way), reading
//! those reference CSVs back, and a PNG of our runs against the reference methods.

use anyhow::{anyhow, bail, Context, Result};
use plotters::prelude::*;
use std::fs::File;
use std::io::{BufRead, BufReader, BufWriter, Write};
use std::path::{Path, PathBuf};

use crate::output::errln;

/// The reference's columns, which every metrics CSV starts with.
pub const REFERENCE_COLUMNS: &str = "episode,step,env_step,total_time,episode_reward,num_inducing_points";

/// Our columns after the reference's: the protocol, then the held-out model error of the
/// model that planned the episode (empty for seed episodes; the `corrected_*` ones without a
/// correction).
pub const OUR_COLUMNS: [&str; 9] = [
    "protocol",
    "mlp_state_mse_1",
    "mlp_reward_mse_1",
    "mlp_state_mse_h",
    "mlp_reward_mse_h",
    "corrected_state_mse_1",
    "corrected_reward_mse_1",
    "corrected_state_mse_h",
    "corrected_reward_mse_h",
];

/// Mean squared errors of one model on one episode: state and reward one step ahead, state
/// and reward at the planning horizon.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ErrorFigures {
    pub state_1: f64,
    pub reward_1: f64,
    pub state_h: f64,
    pub reward_h: f64,
}

/// The held-out error of the model that planned an episode, on that episode.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct HeldOut {
    pub mlp: ErrorFigures,
    pub corrected: Option<ErrorFigures>,
}

/// One line of the metrics CSV: one finished episode.
#[derive(Clone, Debug, PartialEq)]
pub struct EpisodeRow {
    /// 1-based.
    pub episode: u64,
    /// Agent steps before this episode.
    pub step: u64,
    /// Environment steps before this episode (differs from `step` under action repeat).
    pub env_step: u64,
    /// Seconds since the run started, training included.
    pub total_time: f64,
    pub episode_reward: f64,
    /// After the episode's GP refit; 0 without a GP.
    pub num_inducing_points: u64,
    /// "gpmpc" or a "reference…" protocol in our CSVs; `None` in the reference's.
    pub protocol: Option<String>,
    pub held_out: Option<HeldOut>,
}

/// A figure's CSV cell: the shortest repr that parses back to the same f64 (as Python's).
fn cells(f: Option<&ErrorFigures>) -> String {
    match f {
        Some(e) => format!("{:?},{:?},{:?},{:?}", e.state_1, e.reward_1, e.state_h, e.reward_h),
        None => ",,,".into(),
    }
}

/// Writes the metrics CSV one episode at a time.
pub struct CsvWriter {
    out: BufWriter<File>,
    path: PathBuf,
}

impl CsvWriter {
    /// Creates (truncates) `path`, creating its parent folders, and writes the header.
    pub fn create(path: &Path) -> Result<Self> {
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        }
        let file = File::create(path).with_context(|| format!("creating {}", path.display()))?;
        let mut w = CsvWriter { out: BufWriter::new(file), path: path.to_owned() };
        writeln!(w.out, "{REFERENCE_COLUMNS},{}", OUR_COLUMNS.join(","))?;
        w.out.flush().with_context(|| format!("writing {}", w.path.display()))?;
        Ok(w)
    }

    /// Appends one row and flushes it, so a run that dies later keeps its finished episodes.
    pub fn write_row(&mut self, row: &EpisodeRow) -> Result<()> {
        // `{:?}` is the shortest repr that parses back to the same f64, as Python's repr.
        let h = row.held_out.as_ref();
        writeln!(
            self.out,
            "{},{},{},{:?},{:?},{},{},{},{}",
            row.episode,
            row.step,
            row.env_step,
            row.total_time,
            row.episode_reward,
            row.num_inducing_points,
            row.protocol.as_deref().unwrap_or(""),
            cells(h.map(|h| &h.mlp)),
            cells(h.and_then(|h| h.corrected.as_ref()))
        )
        .and_then(|_| self.out.flush())
        .with_context(|| format!("writing {}", self.path.display()))
    }
}

fn parse_u64(field: &str) -> Result<u64> {
    // Tolerates "200.0": pandas writes integer columns as floats once a value was missing.
    if let Ok(v) = field.parse::<u64>() {
        return Ok(v);
    }
    let f: f64 = field.parse().map_err(|_| anyhow!("not an integer: {field:?}"))?;
    if f >= 0.0 && f.fract() == 0.0 && f < 2f64.powi(64) {
        Ok(f as u64)
    } else {
        bail!("not a non-negative integer: {field:?}")
    }
}

/// Reads one metrics CSV (ours or the reference's); columns are found by header name.
pub fn read_metrics_csv(path: &Path) -> Result<Vec<EpisodeRow>> {
    let file = File::open(path).with_context(|| format!("opening {}", path.display()))?;
    let mut lines = BufReader::new(file).lines();
    let header = lines.next().ok_or_else(|| anyhow!("{}: empty file", path.display()))??;
    let names: Vec<&str> = header.trim().split(',').map(str::trim).collect();
    let col = |name: &str| names.iter().position(|n| *n == name).ok_or_else(|| anyhow!("{}: no column {name:?}", path.display()));
    let idx = [col("episode")?, col("step")?, col("env_step")?, col("total_time")?, col("episode_reward")?, col("num_inducing_points")?];
    // Our columns, where the file has them (the reference's files and older runs do not).
    let ours: Option<Vec<usize>> = OUR_COLUMNS.iter().map(|c| names.iter().position(|n| n == c)).collect();
    let mut rows = Vec::new();
    for (n, line) in lines.enumerate() {
        let line = line?;
        let line = line.trim();
        if line.is_empty() {
            continue;
        }
        let f: Vec<&str> = line.split(',').map(str::trim).collect();
        if f.len() != names.len() {
            bail!("{}:{}: {} fields, header has {}", path.display(), n + 2, f.len(), names.len());
        }
        let figures = |at: &[usize]| -> Result<Option<ErrorFigures>> {
            if at.iter().all(|&i| f[i].is_empty()) {
                return Ok(None);
            }
            Ok(Some(ErrorFigures { state_1: f[at[0]].parse()?, reward_1: f[at[1]].parse()?, state_h: f[at[2]].parse()?, reward_h: f[at[3]].parse()? }))
        };
        let parse = || -> Result<EpisodeRow> {
            let (protocol, held_out) = match &ours {
                Some(c) => {
                    let protocol = Some(f[c[0]].to_string()).filter(|p| !p.is_empty());
                    let held_out = figures(&c[1..5])?.map(|mlp| Ok::<_, anyhow::Error>(HeldOut { mlp, corrected: figures(&c[5..9])? })).transpose()?;
                    (protocol, held_out)
                }
                None => (None, None),
            };
            Ok(EpisodeRow {
                protocol,
                held_out,
                episode: parse_u64(f[idx[0]])?,
                step: parse_u64(f[idx[1]])?,
                env_step: parse_u64(f[idx[2]])?,
                total_time: f[idx[3]].parse()?,
                episode_reward: f[idx[4]].parse()?,
                num_inducing_points: parse_u64(f[idx[5]])?,
            })
        };
        rows.push(parse().with_context(|| format!("{}:{}", path.display(), n + 2))?);
    }
    Ok(rows)
}

const REF_PREFIX: &str = "metrics_gp_td_mpc_";

/// (method, seed) of a reference file name `metrics_gp_td_mpc_<METHOD>_<SEED>.csv`.
fn parse_reference_name(name: &str) -> Option<(&str, u64)> {
    let stem = name.strip_prefix(REF_PREFIX)?.strip_suffix(".csv")?;
    let (method, seed) = stem.rsplit_once('_')?;
    Some((method, seed.parse().ok()?))
}

/// The methods that have reference CSVs in `dir`, sorted.
pub fn reference_methods(dir: &Path) -> Result<Vec<String>> {
    let mut methods: Vec<String> = std::fs::read_dir(dir)
        .with_context(|| format!("reading {}", dir.display()))?
        .filter_map(|e| e.ok())
        .filter_map(|e| parse_reference_name(&e.file_name().to_string_lossy()).map(|(m, _)| m.to_owned()))
        .collect();
    methods.sort();
    methods.dedup();
    Ok(methods)
}

/// All seeds' curves of one method from `dir` (e.g. `.../curves/Pendulum-v1`), ordered by
/// seed. `method` is matched whole: "RBF" does not pick up "dkl_RBF".
pub fn load_reference_curves(dir: &Path, method: &str) -> Result<Vec<Vec<EpisodeRow>>> {
    Ok(load_reference_runs(dir, method)?.into_iter().map(|(_, rows)| rows).collect())
}

/// [`load_reference_curves`] with each curve's seed, in seed order.
pub fn load_reference_runs(dir: &Path, method: &str) -> Result<Vec<(u64, Vec<EpisodeRow>)>> {
    let mut files: Vec<(u64, PathBuf)> = std::fs::read_dir(dir)
        .with_context(|| format!("reading {}", dir.display()))?
        .filter_map(|e| e.ok())
        .filter_map(|e| {
            let name = e.file_name().to_string_lossy().into_owned();
            match parse_reference_name(&name) {
                Some((m, seed)) if m == method => Some((seed, e.path())),
                _ => None,
            }
        })
        .collect();
    if files.is_empty() {
        bail!("no {REF_PREFIX}{method}_<SEED>.csv in {}; methods there: {}", dir.display(), reference_methods(dir)?.join(", "));
    }
    files.sort();
    files.into_iter().map(|(seed, p)| Ok((seed, read_metrics_csv(&p)?))).collect()
}

/// Cumulative maximum of `episode_reward` (NaN rewards are passed over).
pub fn best_so_far(rows: &[EpisodeRow]) -> Vec<f64> {
    let mut best = f64::NAN;
    rows.iter()
        .map(|r| {
            best = best.max(r.episode_reward);
            best
        })
        .collect()
}

/// One episode index of a reference method, over the seeds that reached it.
#[derive(Clone, Copy, Debug, PartialEq)]
struct SeedStats {
    step: f64,
    mean: f64,
    min: f64,
    max: f64,
    /// Mean over the seeds of each seed's best-so-far.
    best: f64,
}

fn aggregate(seeds: &[Vec<EpisodeRow>]) -> Vec<SeedStats> {
    let bests: Vec<Vec<f64>> = seeds.iter().map(|s| best_so_far(s)).collect();
    let len = seeds.iter().map(Vec::len).max().unwrap_or(0);
    (0..len)
        .map(|i| {
            let here: Vec<(&EpisodeRow, f64)> = seeds.iter().zip(&bests).filter_map(|(s, b)| s.get(i).map(|r| (r, b[i]))).collect();
            let n = here.len() as f64;
            let rewards = here.iter().map(|(r, _)| r.episode_reward);
            let mean = rewards.clone().sum::<f64>() / n;
            let min = rewards.clone().fold(f64::INFINITY, f64::min);
            let max = rewards.fold(f64::NEG_INFINITY, f64::max);
            let best = here.iter().map(|(_, b)| b).sum::<f64>() / n;
            SeedStats { step: here[0].0.step as f64, mean, min, max, best }
        })
        .collect()
}

/// The chart corner (a box of about a third of each axis, the legend's size) over which the
/// fewest points are drawn, for the legend.
fn quietest_corner(ours: &[(String, Vec<EpisodeRow>)], refs: &[(&str, Vec<SeedStats>)], (x0, x1): (f64, f64), (y0, y1): (f64, f64)) -> SeriesLabelPosition {
    let pts: Vec<(f64, f64)> = ours
        .iter()
        .flat_map(|(_, rows)| {
            let best = best_so_far(rows);
            rows.iter().zip(best).flat_map(|(r, b)| [(r.step as f64, r.episode_reward), (r.step as f64, b)])
        })
        .chain(refs.iter().flat_map(|(_, a)| a.iter().flat_map(|p| [(p.step, p.mean), (p.step, p.min), (p.step, p.max), (p.step, p.best)])))
        .map(|(x, y)| ((x - x0) / (x1 - x0), (y - y0) / (y1 - y0)))
        .collect();
    let (w, h) = (0.4, 0.4);
    [
        (SeriesLabelPosition::LowerRight, 1.0 - w, 0.0),
        (SeriesLabelPosition::UpperLeft, 0.0, 1.0 - h),
        (SeriesLabelPosition::UpperRight, 1.0 - w, 1.0 - h),
        (SeriesLabelPosition::LowerLeft, 0.0, 0.0),
    ]
    .into_iter()
    .min_by_key(|&(_, cx, cy)| pts.iter().filter(|(x, y)| (cx..=cx + w).contains(x) && (cy..=cy + h).contains(y)).count())
    .map(|(pos, _, _)| pos)
    .unwrap()
}

// matplotlib's tab10, so the figure reads like the report's.
const PALETTE: [RGBColor; 10] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(127, 127, 127),
    RGBColor(188, 189, 34),
    RGBColor(23, 190, 207),
];

const FONT: &str = "sans-serif";

/// DejaVu Sans, shipped with the binary (its licence beside it in `sim-bridge/assets/`), so
/// plots have text on any machine, with no font or font library installed.
const FONT_BYTES: &[u8] = include_bytes!("../assets/DejaVuSans.ttf");

/// Registers the shipped font as [`FONT`] (once); whether text can be drawn with it.
pub fn fonts_available() -> bool {
    static REGISTERED: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *REGISTERED.get_or_init(|| {
        plotters::style::register_font(FONT, FontStyle::Normal, FONT_BYTES).is_ok()
            && FontDesc::new(FontFamily::Name(FONT), 12.0, FontStyle::Normal).box_size("Ag").is_ok()
    })
}

/// Plots episode reward against `step`: each of our runs as a line with its best-so-far dashed;
/// each reference method as the mean over its seeds with a min-max band and the seeds' mean
/// best-so-far dashed. Writes a 1000x600 PNG. Without a usable font it still writes the
/// curves, with no text at all, and warns on stderr.
pub fn plot(path: &Path, title: &str, ours: &[(String, Vec<EpisodeRow>)], reference: &[(String, Vec<Vec<EpisodeRow>>)]) -> Result<()> {
    let text = fonts_available();
    if !text {
        errln!("warning: the shipped font could not be loaded; {} gets curves only", path.display());
    }
    draw(path, title, ours, reference, text).map_err(|e| anyhow!("plotting {}: {e}", path.display()))
}

fn draw(
    path: &Path,
    title: &str,
    ours: &[(String, Vec<EpisodeRow>)],
    reference: &[(String, Vec<Vec<EpisodeRow>>)],
    text: bool,
) -> std::result::Result<(), Box<dyn std::error::Error>> {
    let refs: Vec<(&str, Vec<SeedStats>)> = reference.iter().map(|(name, seeds)| (name.as_str(), aggregate(seeds))).collect();

    let xs = ours.iter().flat_map(|(_, rows)| rows.iter().map(|r| r.step as f64)).chain(refs.iter().flat_map(|(_, a)| a.iter().map(|p| p.step)));
    let ys =
        ours.iter().flat_map(|(_, rows)| rows.iter().map(|r| r.episode_reward)).chain(refs.iter().flat_map(|(_, a)| a.iter().flat_map(|p| [p.min, p.max])));
    let range = |it: &mut dyn Iterator<Item = f64>| {
        let (lo, hi) = it.filter(|v| v.is_finite()).fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| (lo.min(v), hi.max(v)));
        if lo > hi {
            (0.0, 1.0)
        } else if lo == hi {
            (lo - 0.5, hi + 0.5)
        } else {
            (lo, hi)
        }
    };
    let (x0, x1) = range(&mut xs.into_iter());
    let (y0, y1) = range(&mut ys.into_iter());
    let pad = 0.04 * (y1 - y0);
    let (y0, y1) = (y0 - pad, y1 + pad);
    // Rewards span -1500 (Pendulum) to -5 (Reacher): enough decimals to tell ticks apart.
    let y_decimals = match y1 - y0 {
        r if r >= 50.0 => 0,
        r if r >= 5.0 => 1,
        _ => 2,
    };
    let legend_at = quietest_corner(ours, &refs, (x0, x1), (y0, y1));

    let with_errors = ours.iter().any(|(_, rows)| rows.iter().any(|r| r.held_out.is_some()));
    let root = BitMapBackend::new(path, (1000, if with_errors { 950 } else { 600 })).into_drawing_area();
    root.fill(&WHITE)?;
    let (top, bottom) = root.split_vertically(600);
    let mut builder = ChartBuilder::on(&top);
    builder.margin(15);
    if text {
        builder.caption(title, (FONT, 24)).x_label_area_size(45).y_label_area_size(75);
    }
    let mut chart = builder.build_cartesian_2d(x0..x1, y0..y1)?;
    let fmt_x = |x: &f64| format!("{x:.0}");
    let fmt_y = |y: &f64| format!("{y:.y_decimals$}");
    let mut mesh = chart.configure_mesh();
    mesh.light_line_style(BLACK.mix(0.06)).bold_line_style(BLACK.mix(0.15));
    if text {
        mesh.x_desc("environment steps")
            .y_desc("episode reward")
            .x_label_formatter(&fmt_x)
            .y_label_formatter(&fmt_y)
            .label_style((FONT, 14))
            .axis_desc_style((FONT, 16));
    } else {
        // Tick labels are text; a bare frame is all that can be drawn.
        mesh.x_labels(0).y_labels(0);
    }
    mesh.draw()?;

    let dashed_legend = |c: RGBColor| {
        move |(x, y): (i32, i32)| {
            let s = c.stroke_width(2);
            EmptyElement::at((x, y)) + PathElement::new(vec![(0, 0), (7, 0)], s) + PathElement::new(vec![(12, 0), (19, 0)], s)
        }
    };
    let solid_legend = |c: RGBColor, w: u32| move |(x, y): (i32, i32)| PathElement::new(vec![(x, y), (x + 19, y)], c.stroke_width(w));

    for (k, (name, agg)) in refs.iter().enumerate() {
        let c = PALETTE[(ours.len() + k) % PALETTE.len()];
        let n = reference[k].1.len();
        let band: Vec<(f64, f64)> = agg.iter().map(|p| (p.step, p.max)).chain(agg.iter().rev().map(|p| (p.step, p.min))).collect();
        chart.draw_series(std::iter::once(Polygon::new(band, c.mix(0.12).filled())))?;
        chart
            .draw_series(LineSeries::new(agg.iter().map(|p| (p.step, p.mean)), c.stroke_width(2)))?
            .label(format!("{name} (mean of {n} seeds, min-max band)"))
            .legend(solid_legend(c, 2));
        chart
            .draw_series(DashedLineSeries::new(agg.iter().map(|p| (p.step, p.best)), 8, 5, c.stroke_width(2)))?
            .label(format!("{name} best so far (mean)"))
            .legend(dashed_legend(c));
    }
    for (k, (name, rows)) in ours.iter().enumerate() {
        let c = PALETTE[k % PALETTE.len()];
        let x: Vec<f64> = rows.iter().map(|r| r.step as f64).collect();
        chart
            .draw_series(LineSeries::new(x.iter().zip(rows).map(|(&x, r)| (x, r.episode_reward)), c.stroke_width(3)))?
            .label(name.clone())
            .legend(solid_legend(c, 3));
        chart.draw_series(rows.iter().zip(&x).map(|(r, &x)| Circle::new((x, r.episode_reward), 3, c.filled())))?;
        chart
            .draw_series(DashedLineSeries::new(x.iter().copied().zip(best_so_far(rows)), 8, 5, c.stroke_width(2)))?
            .label(format!("{name} best so far"))
            .legend(dashed_legend(c));
    }
    if text && !(ours.is_empty() && refs.is_empty()) {
        chart.configure_series_labels().position(legend_at).background_style(WHITE.mix(0.85)).border_style(BLACK.mix(0.4)).label_font((FONT, 14)).draw()?;
    }
    if with_errors {
        draw_model_error(&bottom, ours, (x0, x1), text)?;
    }
    root.present()?;
    Ok(())
}

/// The second panel: per run, the held-out H-step state error of the model that planned each
/// episode, the MLPs alone (solid) and with the correction (dashed), on a log axis.
fn draw_model_error<DB: DrawingBackend>(
    area: &DrawingArea<DB, plotters::coord::Shift>,
    ours: &[(String, Vec<EpisodeRow>)],
    (x0, x1): (f64, f64),
    text: bool,
) -> std::result::Result<(), Box<dyn std::error::Error>>
where
    DB::ErrorType: 'static,
{
    let points = |rows: &[EpisodeRow], pick: fn(&HeldOut) -> Option<f64>| -> Vec<(f64, f64)> {
        rows.iter().filter_map(|r| Some((r.step as f64, pick(r.held_out.as_ref()?)?))).filter(|(_, v)| v.is_finite() && *v > 0.0).collect()
    };
    let mlp = |h: &HeldOut| Some(h.mlp.state_h);
    let corrected = |h: &HeldOut| h.corrected.map(|c| c.state_h);
    let all: Vec<f64> = ours.iter().flat_map(|(_, rows)| points(rows, mlp).into_iter().chain(points(rows, corrected))).map(|(_, v)| v).collect();
    let lo = all.iter().copied().fold(f64::INFINITY, f64::min);
    let hi = all.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    let (lo, hi) = if lo <= hi { (lo / 1.5, hi * 1.5) } else { (1e-3, 1.0) };
    let mut builder = ChartBuilder::on(area);
    builder.margin(15);
    if text {
        builder.caption("held-out model error, H-step state MSE (solid: MLP, dashed: MLP + GP)", (FONT, 16)).x_label_area_size(40).y_label_area_size(75);
    }
    let mut chart = builder.build_cartesian_2d(x0..x1, (lo..hi).log_scale())?;
    let mut mesh = chart.configure_mesh();
    mesh.light_line_style(BLACK.mix(0.06)).bold_line_style(BLACK.mix(0.15));
    let fmt_x = |x: &f64| format!("{x:.0}");
    let fmt_y = |y: &f64| format!("{y:.1e}");
    if text {
        mesh.x_desc("environment steps").x_label_formatter(&fmt_x).y_label_formatter(&fmt_y).label_style((FONT, 12)).axis_desc_style((FONT, 14));
    } else {
        mesh.x_labels(0).y_labels(0);
    }
    mesh.draw()?;
    for (k, (_, rows)) in ours.iter().enumerate() {
        let c = PALETTE[k % PALETTE.len()];
        let m = points(rows, mlp);
        chart.draw_series(LineSeries::new(m.iter().copied(), c.stroke_width(2)))?;
        chart.draw_series(m.iter().map(|&p| Circle::new(p, 3, c.filled())))?;
        chart.draw_series(DashedLineSeries::new(points(rows, corrected), 8, 5, c.stroke_width(2)))?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tmp(name: &str) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("gpmpc-report-test-{}-{name}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        dir
    }

    fn row(episode: u64, reward: f64) -> EpisodeRow {
        EpisodeRow {
            episode,
            step: (episode - 1) * 200,
            env_step: (episode - 1) * 200,
            total_time: 0.1 * episode as f64 + 1e-9,
            episode_reward: reward,
            num_inducing_points: 256,
            protocol: Some("reference".into()),
            held_out: None,
        }
    }

    #[test]
    fn csv_round_trip_is_exact_and_flushed_per_row() {
        let dir = tmp("csv");
        let path = dir.join("sub/metrics.csv");
        let figures = ErrorFigures { state_1: 0.25, reward_1: 1e-7, state_h: 3.5, reward_h: 0.1 };
        let rows = [
            row(1, -909.6811093647008),
            row(2, -0.1),
            EpisodeRow { held_out: Some(HeldOut { mlp: figures, corrected: None }), ..row(3, -120.0) },
            EpisodeRow { held_out: Some(HeldOut { mlp: figures, corrected: Some(ErrorFigures { state_h: 0.5, ..figures }) }), ..row(4, 1e-300) },
        ];
        let mut w = CsvWriter::create(&path).unwrap();
        for (i, r) in rows.iter().enumerate() {
            w.write_row(r).unwrap();
            // Without dropping the writer, the file already holds every row written so far.
            assert_eq!(read_metrics_csv(&path).unwrap(), rows[..=i]);
        }
        drop(w);
        let text = std::fs::read_to_string(&path).unwrap();
        assert!(text.lines().next().unwrap().starts_with(&format!("{REFERENCE_COLUMNS},protocol,mlp_state_mse_1,")));
        assert_eq!(text.lines().nth(2).unwrap(), format!("2,200,200,{:?},-0.1,256,reference,,,,,,,,", 0.1 * 2.0 + 1e-9));
        assert_eq!(text.lines().nth(3), Some("3,400,400,0.30000000100000007,-120.0,256,reference,0.25,1e-7,3.5,0.1,,,,"));
        // The reference's own files (six columns) still read.
        std::fs::write(&path, format!("{REFERENCE_COLUMNS}\n1,0,0,1.5,-3.0,0\n")).unwrap();
        let reference = read_metrics_csv(&path).unwrap();
        assert_eq!((reference[0].protocol.as_ref(), reference[0].held_out), (None, None));
        std::fs::remove_dir_all(dir).unwrap();
    }

    #[test]
    fn best_so_far_is_the_running_max() {
        let rows: Vec<EpisodeRow> = [-5.0, -7.0, -3.0, f64::NAN, -4.0, -1.0].iter().enumerate().map(|(i, &r)| row(i as u64 + 1, r)).collect();
        assert_eq!(best_so_far(&rows), vec![-5.0, -5.0, -3.0, -3.0, -3.0, -1.0]);
        assert!(best_so_far(&[]).is_empty());
    }

    #[test]
    fn reference_loading_matches_method_names_whole() {
        let dir = tmp("refs");
        let write = |name: &str, rewards: &[f64]| {
            let mut w = CsvWriter::create(&dir.join(name)).unwrap();
            for (i, &r) in rewards.iter().enumerate() {
                w.write_row(&row(i as u64 + 1, r)).unwrap();
            }
        };
        write("metrics_gp_td_mpc_RBF_10.csv", &[-3.0]);
        write("metrics_gp_td_mpc_RBF_2.csv", &[-2.0, -1.0]);
        write("metrics_gp_td_mpc_dkl_RBF_1.csv", &[-9.0]);
        std::fs::write(dir.join("notes.txt"), "x").unwrap();
        let curves = load_reference_curves(&dir, "RBF").unwrap();
        assert_eq!(curves.len(), 2);
        assert_eq!(curves[0].len(), 2); // seed 2 sorts before seed 10
        assert_eq!(curves[1][0].episode_reward, -3.0);
        assert_eq!(load_reference_curves(&dir, "dkl_RBF").unwrap().len(), 1);
        let err = load_reference_curves(&dir, "SM").unwrap_err().to_string();
        assert!(err.contains("RBF, dkl_RBF"), "{err}");
        assert_eq!(reference_methods(&dir).unwrap(), ["RBF", "dkl_RBF"]);

        let agg = aggregate(&curves);
        assert_eq!(agg[0], SeedStats { step: 0.0, mean: -2.5, min: -3.0, max: -2.0, best: -2.5 });
        assert_eq!(agg[1], SeedStats { step: 200.0, mean: -1.0, min: -1.0, max: -1.0, best: -1.0 });
        std::fs::remove_dir_all(dir).unwrap();
    }

    #[test]
    fn reads_pandas_style_numbers_and_rejects_bad_rows() {
        let dir = tmp("parse");
        let p = dir.join("m.csv");
        std::fs::write(&p, format!("{REFERENCE_COLUMNS}\n1,0.0,0,1.5e-3,-1e+2,0\n\n")).unwrap();
        let rows = read_metrics_csv(&p).unwrap();
        assert_eq!((rows[0].total_time, rows[0].episode_reward), (0.0015, -100.0));
        std::fs::write(&p, format!("{REFERENCE_COLUMNS}\n1,0,0,1.0,-1.0\n")).unwrap();
        assert!(read_metrics_csv(&p).unwrap_err().to_string().contains(":2:"));
        std::fs::remove_dir_all(dir).unwrap();
    }

    #[test]
    fn plot_writes_a_png() {
        let dir = tmp("plot");
        let path = dir.join("curve.png");
        let ours = vec![("ours".to_string(), vec![row(1, -900.0), row(2, -300.0), row(3, -400.0)])];
        let reference = vec![("NA".to_string(), vec![vec![row(1, -1000.0), row(2, -500.0)], vec![row(1, -800.0)]])];
        plot(&path, "test", &ours, &reference).unwrap();
        let bytes = std::fs::read(&path).unwrap();
        assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n");
        let height = |b: &[u8]| u32::from_be_bytes([b[20], b[21], b[22], b[23]]);
        assert_eq!(height(&bytes), 600);
        // Runs with held-out model errors get the second panel.
        let e = ErrorFigures { state_1: 0.01, reward_1: 0.1, state_h: 0.2, reward_h: 0.3 };
        let with = vec![(
            "ours".to_string(),
            vec![row(1, -900.0), EpisodeRow { held_out: Some(HeldOut { mlp: e, corrected: Some(ErrorFigures { state_h: 0.05, ..e }) }), ..row(2, -300.0) }],
        )];
        plot(&path, "test", &with, &reference).unwrap();
        assert_eq!(height(&std::fs::read(&path).unwrap()), 950);
        plot(&dir.join("empty.png"), "empty", &[], &[]).unwrap();
        std::fs::remove_dir_all(dir).unwrap();
    }
}
