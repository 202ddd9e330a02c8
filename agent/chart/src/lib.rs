//! Charts as PNG or SVG, drawn with plotters in the embedded DejaVu Sans font: line charts
//! (learning curves, alone or as panels side by side with one legend below them) and histograms
//! (return distributions). Each chart is drawn once, generic over the plotters backend, and
//! written crash-safely. Also captions over video frames ([`caption_frame`]).

use anyhow::Context;
use fowm_common::frames::png_sized;
use fowm_common::write_atomically;
use plotters::coord::types::RangedCoordf64;
use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};
use plotters::style::{register_font, FontStyle};
use std::path::Path;
use std::sync::OnceLock;

/// Image size in pixels (the SVG's too) of one chart; panels side by side are each this wide.
const SIZE: (u32, u32) = (800, 500);
/// Height of one row of the legend below the plot.
const LEGEND_ROW: u32 = 24;
/// Legend entries per row.
const LEGEND_COLUMNS: usize = 3;
/// The font family every text uses: DejaVu Sans, registered under this name.
const FONT: &str = "sans-serif";
const FONT_BYTES: &[u8] = include_bytes!("../assets/DejaVuSans.ttf");
const INK: RGBColor = RGBColor(40, 40, 40);
/// Series colours, in order (Tableau 10).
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

/// One named line of a line chart.
pub struct Series {
    pub label: String,
    pub points: Vec<(f64, f64)>,
    /// Thin lines under it in its colour, e.g. each seed's curve under the mean.
    pub runs: Vec<Vec<(f64, f64)>>,
}

/// A line chart: learning curves.
pub struct LineChart<'a> {
    pub title: &'a str,
    pub x_label: &'a str,
    pub y_label: &'a str,
    pub series: &'a [Series],
    /// Fixed y range (e.g. 0..=100 for success %; points beyond it are drawn at its edge), else
    /// fitted to the data.
    pub y_range: Option<(f64, f64)>,
    /// A vertical line with a label, e.g. where offline pretraining ends and online finetuning
    /// begins; the region left of it is lightly shaded.
    pub phase_boundary: Option<(f64, &'a str)>,
    /// A label inside the shaded region, whose x ticks are then left blank (its x scale is not
    /// the axis's, e.g. offline updates drawn shorter than online steps).
    pub shaded_label: Option<&'a str>,
}

/// Writes `chart` to `path` (`.png` or `.svg`), skipping non-finite points.
pub fn line_chart(path: &Path, chart: &LineChart) -> anyhow::Result<()> {
    save(path, &Panels { panels: &[(chart, &[])] })
}

/// A shaded band around a series, e.g. a confidence interval: (x, low, high) points.
pub type Band = Vec<(f64, f64, f64)>;

/// As [`line_chart`], with `bands[i]` shaded around `chart.series[i]` in its colour (a band may
/// be empty; extra bands are ignored).
pub fn line_chart_with_bands(path: &Path, chart: &LineChart, bands: &[Band]) -> anyhow::Result<()> {
    save(path, &Panels { panels: &[(chart, bands)] })
}

/// Line charts with bands side by side in one image, with one legend below them: the first
/// panel's series labels (the panels show the same series, e.g. success beside return).
pub fn line_charts_side_by_side(
    path: &Path,
    panels: &[(&LineChart, &[Band])],
) -> anyhow::Result<()> {
    anyhow::ensure!(!panels.is_empty(), "no panels to draw");
    save(path, &Panels { panels })
}

/// Line charts with bands around their series, side by side.
struct Panels<'a> {
    panels: &'a [(&'a LineChart<'a>, &'a [Band])],
}

/// A histogram from bin edges (len = counts.len() + 1) and counts.
pub fn histogram(
    path: &Path,
    title: &str,
    x_label: &str,
    edges: &[f64],
    counts: &[usize],
) -> anyhow::Result<()> {
    save(path, &Histogram { title, x_label, edges, counts })
}

/// The arguments of [`histogram`].
struct Histogram<'a> {
    title: &'a str,
    x_label: &'a str,
    edges: &'a [f64],
    counts: &'a [usize],
}

/// A chart drawn on any plotters backend.
trait Draw {
    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> anyhow::Result<()>
    where
        DB::ErrorType: 'static;

    /// The image's size in pixels.
    fn size(&self) -> (u32, u32) {
        SIZE
    }
}

/// Draws `chart` and writes it atomically in the format named by `path`'s extension.
fn save(path: &Path, chart: &impl Draw) -> anyhow::Result<()> {
    let write = || {
        let extension = path.extension().map(|e| e.to_string_lossy().to_ascii_lowercase());
        match extension.as_deref() {
            Some("png") => {
                let size = chart.size();
                let mut rgb = vec![0u8; 3 * size.0 as usize * size.1 as usize];
                draw_on(BitMapBackend::with_buffer(&mut rgb, size), chart)?;
                write_atomically(path, &png_sized(&rgb, size)?)
            }
            Some("svg") => {
                let mut svg = String::new();
                draw_on(SVGBackend::with_string(&mut svg, chart.size()), chart)?;
                write_atomically(path, svg.as_bytes())
            }
            other => anyhow::bail!(
                "unsupported chart format {}: use .png or .svg",
                other.map_or("(no extension)".into(), |e| format!("`.{e}`"))
            ),
        }
    };
    write().with_context(|| format!("cannot write the chart {}", path.display()))
}

/// Draws `chart` on a white `backend` and presents it.
fn draw_on<DB: DrawingBackend>(backend: DB, chart: &impl Draw) -> anyhow::Result<()>
where
    DB::ErrorType: 'static,
{
    register_font_once()?;
    let root = backend.into_drawing_area();
    root.fill(&WHITE)?;
    chart.draw(&root)?;
    root.present()?;
    Ok(())
}

/// Writes `text` over the top of an RGB frame (`width` × `height`, row-major RGB triples) on a
/// dark strip, in green when `good`, else white: evaluation videos' step, return and success.
pub fn caption_frame(
    rgb: &mut [u8],
    width: u32,
    height: u32,
    text: &str,
    good: bool,
) -> anyhow::Result<()> {
    anyhow::ensure!(
        rgb.len() == 3 * width as usize * height as usize,
        "a {width}×{height} RGB frame has {} bytes, not {}",
        3 * width as usize * height as usize,
        rgb.len()
    );
    register_font_once()?;
    let size = (height / 16).max(8);
    let root = BitMapBackend::with_buffer(rgb, (width, height)).into_drawing_area();
    let strip = Rectangle::new([(0, 0), (width as i32, size as i32 + 4)], BLACK.mix(0.6).filled());
    root.draw(&strip)?;
    let colour = if good { RGBColor(120, 230, 120) } else { WHITE };
    let style = (FONT, size).into_font().color(&colour).pos(Pos::new(HPos::Left, VPos::Top));
    root.draw(&Text::new(text.to_owned(), (4, 2), style))?;
    root.present()?;
    Ok(())
}

/// Registers the embedded DejaVu Sans as [`FONT`], once per process.
fn register_font_once() -> anyhow::Result<()> {
    static REGISTERED: OnceLock<bool> = OnceLock::new();
    let registered =
        REGISTERED.get_or_init(|| register_font(FONT, FontStyle::Normal, FONT_BYTES).is_ok());
    anyhow::ensure!(*registered, "the embedded font DejaVuSans.ttf is invalid");
    Ok(())
}

impl Draw for Panels<'_> {
    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> anyhow::Result<()>
    where
        DB::ErrorType: 'static,
    {
        let labels = self.labels();
        let (plots, legend) = root.split_vertically(SIZE.1);
        let areas = plots.split_evenly((1, self.panels.len()));
        for (area, (chart, bands)) in areas.iter().zip(self.panels) {
            draw_panel(area, chart, bands)?;
        }
        let (width, _) = legend.dim_in_pixel();
        let column = width as i32 / LEGEND_COLUMNS as i32;
        for (i, label) in labels.iter().enumerate() {
            let colour = PALETTE[i % PALETTE.len()];
            let (x, y) = (
                16 + column * (i % LEGEND_COLUMNS) as i32,
                6 + LEGEND_ROW as i32 * (i / LEGEND_COLUMNS) as i32 + LEGEND_ROW as i32 / 2,
            );
            legend.draw(&PathElement::new([(x, y), (x + 24, y)], colour.stroke_width(2)))?;
            legend.draw(&Circle::new((x + 12, y), 3, colour.filled()))?;
            let style = (FONT, 14).into_font().color(&INK).pos(Pos::new(HPos::Left, VPos::Center));
            legend.draw(&Text::new(label.to_string(), (x + 32, y), style))?;
        }
        Ok(())
    }

    fn size(&self) -> (u32, u32) {
        let rows = self.labels().len().div_ceil(LEGEND_COLUMNS) as u32;
        let legend_height = if rows == 0 { 0 } else { rows * LEGEND_ROW + 12 };
        (SIZE.0 * self.panels.len() as u32, SIZE.1 + legend_height)
    }
}

impl Panels<'_> {
    /// The legend's entries: the first panel's series labels (empty ones left out).
    fn labels(&self) -> Vec<&str> {
        let series = self.panels[0].0.series.iter();
        series.map(|s| s.label.as_str()).filter(|l| !l.is_empty()).collect()
    }
}

/// One line chart with `bands[i]` around `chart.series[i]` and thin lines of each series' runs
/// under it, on `area` (its legend is drawn by the caller, below every panel).
fn draw_panel<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    this: &LineChart,
    bands: &[Band],
) -> anyhow::Result<()>
where
    DB::ErrorType: 'static,
{
    let finite = |points: &[(f64, f64)]| -> Vec<(f64, f64)> {
        points.iter().copied().filter(|(x, y)| x.is_finite() && y.is_finite()).collect()
    };
    let lines: Vec<Vec<(f64, f64)>> = this.series.iter().map(|s| finite(&s.points)).collect();
    let runs: Vec<Vec<Vec<(f64, f64)>>> =
        this.series.iter().map(|s| s.runs.iter().map(|r| finite(r)).collect()).collect();
    let bands: Vec<Band> = bands
        .iter()
        .take(lines.len())
        .map(|b| {
            b.iter().copied().filter(|p| p.0.is_finite() && p.1.is_finite() && p.2.is_finite())
        })
        .map(Iterator::collect)
        .collect();
    let boundary = this.phase_boundary.filter(|(x, _)| x.is_finite());
    let all_points = || lines.iter().chain(runs.iter().flatten()).flatten();
    let xs = all_points().map(|p| p.0).chain(boundary.map(|b| b.0));
    let x = fit(xs.chain(bands.iter().flatten().map(|p| p.0)), 0.03);
    // Points stay within a fixed y range; a little room around it keeps markers off the axes.
    let fixed = this.y_range.filter(|&(lo, hi)| lo.is_finite() && hi.is_finite() && lo < hi);
    let (clip, y) = match fixed {
        Some(range) => (range, widen(range, 0.02)),
        None => {
            let band_ys = bands.iter().flatten().flat_map(|p| [p.1, p.2]);
            let y = fit(all_points().map(|p| p.1).chain(band_ys), 0.05);
            (y, y)
        }
    };
    let blank_before = boundary.filter(|_| this.shaded_label.is_some()).map(|b| b.0);
    let mut chart = axes(area, this.title, this.x_label, this.y_label, x, y, blank_before)?;
    if let Some((at, label)) = boundary {
        let shaded = [(x.0, y.0), (at, y.1)];
        chart.draw_series([Rectangle::new(shaded, BLACK.mix(0.06).filled())])?;
        chart.draw_series(LineSeries::new([(at, y.0), (at, y.1)], INK.stroke_width(1)))?;
        // The label sits right of the line, or left of it near the right edge.
        let near_right = at > x.0 + 0.7 * (x.1 - x.0);
        let (side, dx) = if near_right { (HPos::Right, -6) } else { (HPos::Left, 6) };
        let style = (FONT, 14).into_font().color(&INK).pos(Pos::new(side, VPos::Top));
        chart.draw_series([
            EmptyElement::at((at, y.1)) + Text::new(label.to_string(), (dx, 6), style)
        ])?;
        if let Some(text) = this.shaded_label {
            let style =
                (FONT, 13).into_font().color(&INK).pos(Pos::new(HPos::Center, VPos::Bottom));
            chart.draw_series([EmptyElement::at(((x.0 + at) / 2.0, y.0))
                + Text::new(text.to_string(), (0, -6), style)])?;
        }
    }
    for (i, band) in bands.iter().enumerate().filter(|(_, b)| !b.is_empty()) {
        let colour = PALETTE[i % PALETTE.len()];
        let clamp = |v: f64| v.clamp(clip.0, clip.1);
        let upper = band.iter().map(|&(bx, _, hi)| (bx, clamp(hi)));
        let lower = band.iter().rev().map(|&(bx, lo, _)| (bx, clamp(lo)));
        let outline: Vec<(f64, f64)> = upper.chain(lower).collect();
        chart.draw_series([Polygon::new(outline, colour.mix(0.18).filled())])?;
    }
    let clipped = |points: &[(f64, f64)]| -> Vec<(f64, f64)> {
        points.iter().map(|&(px, py)| (px, py.clamp(clip.0, clip.1))).collect()
    };
    for (i, series_runs) in runs.iter().enumerate() {
        let colour = PALETTE[i % PALETTE.len()];
        for run in series_runs {
            chart.draw_series(LineSeries::new(clipped(run), colour.mix(0.35).stroke_width(1)))?;
        }
    }
    for (i, points) in lines.iter().enumerate() {
        let colour = PALETTE[i % PALETTE.len()];
        chart
            .draw_series(LineSeries::new(clipped(points), colour.stroke_width(2)).point_size(3))?;
    }
    Ok(())
}

impl Draw for Histogram<'_> {
    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> anyhow::Result<()>
    where
        DB::ErrorType: 'static,
    {
        let (edges, counts) = (self.edges, self.counts);
        anyhow::ensure!(
            edges.len() == counts.len() + 1 || counts.is_empty() && edges.len() <= 1,
            "a histogram of {} bins needs {} edges, not {}",
            counts.len(),
            counts.len() + 1,
            edges.len()
        );
        let bins: Vec<(f64, f64, usize)> = edges
            .windows(2)
            .zip(counts)
            .filter(|(edge, _)| edge[0].is_finite() && edge[1].is_finite())
            .map(|(edge, &count)| (edge[0], edge[1], count))
            .collect();
        let x = fit(bins.iter().flat_map(|&(lo, hi, _)| [lo, hi]), 0.02);
        let most = bins.iter().map(|b| b.2).max().unwrap_or(0).max(1);
        let y = (0.0, most as f64 * 1.08);
        let mut chart = axes(root, self.title, self.x_label, "count", x, y, None)?;
        let fill = PALETTE[0].mix(0.8).filled();
        let outline = PALETTE[0].stroke_width(1);
        let bars = bins.iter().filter(|b| b.2 > 0);
        chart.draw_series(
            bars.clone().map(|&(lo, hi, n)| Rectangle::new([(lo, 0.0), (hi, n as f64)], fill)),
        )?;
        chart.draw_series(
            bars.map(|&(lo, hi, n)| Rectangle::new([(lo, 0.0), (hi, n as f64)], outline)),
        )?;
        Ok(())
    }
}

/// The chart's coordinates over `x` × `y`, with title, axis labels, round ticks (none on x below
/// `blank_before`) and a light grid.
fn axes<'a, DB: DrawingBackend>(
    root: &'a DrawingArea<DB, Shift>,
    title: &str,
    x_label: &str,
    y_label: &str,
    x: (f64, f64),
    y: (f64, f64),
    blank_before: Option<f64>,
) -> anyhow::Result<ChartContext<'a, DB, Cartesian2d<RangedCoordf64, RangedCoordf64>>>
where
    DB::ErrorType: 'static,
{
    let mut chart = ChartBuilder::on(root)
        .caption(title, (FONT, 22).into_font().color(&INK))
        .margin(16)
        .x_label_area_size(52)
        .y_label_area_size(72)
        .build_cartesian_2d(x.0..x.1, y.0..y.1)?;
    chart
        .configure_mesh()
        .x_desc(x_label)
        .y_desc(y_label)
        .axis_desc_style((FONT, 16).into_font().color(&INK))
        .label_style((FONT, 14).into_font().color(&INK))
        .axis_style(INK.mix(0.8))
        .bold_line_style(BLACK.mix(0.08))
        .light_line_style(TRANSPARENT)
        .x_labels(8)
        .y_labels(6)
        .x_label_formatter(&|v| match blank_before {
            Some(at) if *v < at => String::new(),
            _ => tick(*v),
        })
        .y_label_formatter(&|v| tick(*v))
        .draw()?;
    Ok(chart)
}

/// The range of `values` widened by `pad` of its span on each side; a sensible range when there
/// are no values or all are equal.
fn fit(values: impl Iterator<Item = f64>, pad: f64) -> (f64, f64) {
    let (lo, hi) =
        values.fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| (lo.min(v), hi.max(v)));
    if lo > hi {
        return (0.0, 1.0);
    }
    if lo == hi {
        let half = if lo == 0.0 { 1.0 } else { lo.abs() * 0.1 };
        return (lo - half, hi + half);
    }
    widen((lo, hi), pad)
}

/// `range` widened by `pad` of its span on each side.
fn widen((lo, hi): (f64, f64), pad: f64) -> (f64, f64) {
    let pad = (hi - lo) * pad;
    (lo - pad, hi + pad)
}

/// A tick label: at most four decimals, large values with a k/M/G suffix (`12.5k`), tiny ones in
/// scientific notation.
fn tick(value: f64) -> String {
    let (scaled, decimals, suffix) = match value.abs() {
        v if v >= 1e9 => (value / 1e9, 2, "G"),
        v if v >= 1e6 => (value / 1e6, 2, "M"),
        v if v >= 1e4 => (value / 1e3, 2, "k"),
        v if v > 0.0 && v < 1e-3 => return format!("{value:.1e}"),
        _ => (value, 4, ""),
    };
    let text = format!("{scaled:.decimals$}");
    let text = text.trim_end_matches('0').trim_end_matches('.');
    format!("{}{suffix}", if text == "-0" { "0" } else { text })
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::fs;

    #[test]
    fn a_caption_darkens_the_frames_top_and_writes_its_text() {
        let (width, height) = (96u32, 64u32);
        let mut frame = vec![200u8; 3 * (width * height) as usize];
        caption_frame(&mut frame, width, height, "step 3  return -1.2", true).unwrap();
        let strip = &frame[..3 * width as usize * 12];
        assert!(strip.chunks(3).filter(|p| p[0] < 100).count() > strip.len() / 6, "dark strip");
        assert!(strip.chunks(3).any(|p| p[1] > 150 && p[1] > p[0] + 40), "green text");
        assert!(frame[3 * (width * (height - 1)) as usize..].iter().all(|&c| c == 200), "below");
        let err = caption_frame(&mut frame[1..], width, height, "x", false).unwrap_err();
        assert!(err.to_string().contains("a 96×64 RGB frame has 18432 bytes"), "{err}");
    }

    fn curves() -> Vec<Series> {
        let curve = |label: &str, scale: f64| Series {
            label: label.into(),
            points: (0..=10).map(|i| (i as f64 * 10_000.0, scale * (i * i) as f64)).collect(),
            runs: Vec::new(),
        };
        vec![curve("TD-MPC", 1.0), curve("TD-MPC + data", 0.9)]
    }

    fn learning_curve(series: &[Series]) -> LineChart<'_> {
        LineChart {
            title: "reach success",
            x_label: "update step",
            y_label: "success %",
            series,
            y_range: Some((0.0, 100.0)),
            phase_boundary: Some((40_000.0, "online finetuning")),
            shaded_label: None,
        }
    }

    /// Checks that `path` decodes as a PNG of `size(width, height)` with axes and text drawn on
    /// it.
    fn assert_png_sized(path: &Path, size: impl Fn(u32, u32) -> bool) {
        let bytes = fs::read(path).unwrap();
        assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n", "{} is a PNG", path.display());
        assert_eq!(&bytes[12..16], b"IHDR");
        let width = u32::from_be_bytes(bytes[16..20].try_into().unwrap());
        let height = u32::from_be_bytes(bytes[20..24].try_into().unwrap());
        assert!(size(width, height), "{} is {width}×{height}", path.display());
        let mut reader = png::Decoder::new(std::io::Cursor::new(&bytes)).read_info().unwrap();
        let mut rgb = vec![0; reader.output_buffer_size().unwrap()];
        reader.next_frame(&mut rgb).unwrap();
        let inked = rgb.chunks_exact(3).filter(|p| p != &[255, 255, 255]).count();
        assert!(inked > 2_000, "{} has only {inked} non-white pixels", path.display());
    }

    /// [`assert_png_sized`]: one 800×500 chart, with its legend's rows below it.
    fn assert_png(path: &Path) {
        assert_png_sized(path, |w, h| {
            w == SIZE.0 && (SIZE.1..=SIZE.1 + 4 * LEGEND_ROW + 12).contains(&h)
        });
    }

    /// The texts of an SVG's `<text>` elements.
    fn svg_texts(path: &Path) -> Vec<String> {
        let svg = fs::read_to_string(path).unwrap();
        let text = |t: &str| t[t.find('>').unwrap() + 1..t.find("</text>").unwrap()].trim().into();
        svg.split("<text").skip(1).map(text).collect()
    }

    /// Writes a chart as PNG and as SVG with `write`, checks both and returns the SVG's texts.
    fn write_both(write: impl Fn(&Path) -> anyhow::Result<()>) -> Vec<String> {
        let dir = tempfile::tempdir().unwrap();
        let (png, svg) = (dir.path().join("chart.png"), dir.path().join("chart.svg"));
        write(&png).unwrap();
        write(&svg).unwrap();
        assert_png(&png);
        assert_eq!(fs::read_dir(dir.path()).unwrap().count(), 2, "no temporary is left");
        svg_texts(&svg)
    }

    #[test]
    fn line_chart_has_title_legend_and_phase_label() {
        let series = curves();
        let texts = write_both(|path| line_chart(path, &learning_curve(&series)));
        for text in ["reach success", "update step", "success %", "TD-MPC", "TD-MPC + data"] {
            assert!(texts.iter().any(|t| t == text), "no text {text:?} in {texts:?}");
        }
        assert!(texts.iter().any(|t| t == "online finetuning"), "{texts:?}");
        assert!(texts.iter().any(|t| t == "40k"), "round ticks with a suffix: {texts:?}");
    }

    #[test]
    fn line_chart_with_bands_draws_them_and_ignores_bad_ones() {
        let series = curves();
        let band = |s: &Series| s.points.iter().map(|&(x, y)| (x, y - 5.0, y + 5.0)).collect();
        let bands: Vec<Band> = vec![band(&series[0]), vec![(0.0, f64::NAN, 1.0)], band(&series[1])];
        let texts =
            write_both(|path| line_chart_with_bands(path, &learning_curve(&series), &bands));
        assert!(texts.iter().any(|t| t == "TD-MPC + data"), "{texts:?}");
        let dir = tempfile::tempdir().unwrap();
        let svg = dir.path().join("bands.svg");
        line_chart_with_bands(&svg, &learning_curve(&series), &bands[..1]).unwrap();
        let text = fs::read_to_string(&svg).unwrap();
        assert_eq!(text.matches("<polygon").count(), 1, "one band drawn");
    }

    #[test]
    fn histogram_has_title_and_axis_labels() {
        let edges: Vec<f64> = (0..=10).map(|i| -50.0 + 15.0 * i as f64).collect();
        let counts = [1, 3, 7, 12, 20, 18, 11, 6, 2, 1];
        let texts = write_both(|path| histogram(path, "reach returns", "return", &edges, &counts));
        for text in ["reach returns", "return", "count"] {
            assert!(texts.iter().any(|t| t == text), "no text {text:?} in {texts:?}");
        }
    }

    #[test]
    fn ticks_are_short() {
        let cases = [(0.0, "0"), (-0.0, "0"), (0.25, "0.25"), (0.1 + 0.2, "0.3"), (-2.0, "-2")];
        let more = [(2500.0, "2500"), (12_500.0, "12.5k"), (3e6, "3M"), (2e-5, "2.0e-5")];
        for (value, text) in cases.into_iter().chain(more) {
            assert_eq!(tick(value), text);
        }
    }

    #[test]
    fn panels_stand_side_by_side_over_one_legend_with_each_run_drawn_thin() {
        let mut series = curves();
        series[0].runs =
            vec![vec![(0.0, 0.0), (50_000.0, 30.0)], vec![(0.0, 5.0), (50_000.0, 10.0)]];
        let success = learning_curve(&series);
        let shaded = LineChart {
            title: "reach return",
            y_range: None,
            shaded_label: Some("offline: 2000 updates"),
            ..learning_curve(&series)
        };
        let dir = tempfile::tempdir().unwrap();
        let (png, svg) = (dir.path().join("both.png"), dir.path().join("both.svg"));
        for path in [&png, &svg] {
            line_charts_side_by_side(path, &[(&success, &[]), (&shaded, &[])]).unwrap();
        }
        // Two panels of 800 over one legend row (2 series).
        assert_png_sized(&png, |w, h| (w, h) == (2 * SIZE.0, SIZE.1 + LEGEND_ROW + 12));
        let texts = svg_texts(&svg);
        for text in ["reach success", "reach return", "offline: 2000 updates"] {
            assert!(texts.iter().any(|t| t == text), "no text {text:?} in {texts:?}");
        }
        let legend = texts.iter().filter(|t| *t == "TD-MPC").count();
        assert_eq!(legend, 1, "one legend for both panels: {texts:?}");
        // Left of the boundary (40k) the shaded panel's ticks are blank, the other's are not.
        assert_eq!(texts.iter().filter(|t| *t == "20k").count(), 1, "{texts:?}");
        let svg_text = fs::read_to_string(&svg).unwrap();
        assert!(svg_text.matches("<polyline").count() >= 2 * 4 + 2, "means and runs drawn");
        assert!(line_charts_side_by_side(&png, &[]).is_err(), "no panels");
    }

    #[test]
    fn overwrites_an_existing_chart() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("curve.png");
        fs::write(&path, b"old").unwrap();
        line_chart(&path, &learning_curve(&curves())).unwrap();
        assert_png(&path);
    }

    #[test]
    fn other_extensions_are_refused_by_name() {
        let dir = tempfile::tempdir().unwrap();
        for (name, named) in [("chart.jpg", "`.jpg`"), ("chart", "no extension")] {
            let path = dir.path().join(name);
            let error = histogram(&path, "t", "x", &[0.0, 1.0], &[1]).unwrap_err();
            let message = format!("{error:#}");
            for part in [named, ".png", ".svg", &path.display().to_string()] {
                assert!(message.contains(part), "{part:?} not in {message:?}");
            }
        }
        assert_eq!(fs::read_dir(dir.path()).unwrap().count(), 0, "nothing is written");
    }

    #[test]
    fn degenerate_line_charts_are_drawn() {
        let series = |points: &[(f64, f64)]| {
            vec![Series { label: "s".into(), points: points.into(), runs: Vec::new() }]
        };
        let nan = f64::NAN;
        let cases = [
            vec![],
            series(&[]),
            series(&[(3.0, 7.0)]),
            series(&[(1.0, 5.0), (2.0, 5.0), (3.0, 5.0)]),
            series(&[(0.0, 0.0), (0.0, 0.0)]),
            series(&[(nan, 1.0), (1.0, f64::INFINITY), (2.0, nan), (f64::NEG_INFINITY, 0.0)]),
            series(&[(nan, nan), (1.0, 2.0), (2.0, 150.0), (3.0, -20.0)]),
            series(&[(-1e300, 1e300), (1e300, -1e300)]),
            vec![Series {
                label: String::new(),
                points: vec![(0.0, 1.0), (1.0, 2.0)],
                runs: vec![vec![(0.5, f64::NAN)]],
            }],
        ];
        for series in &cases {
            for (y_range, phase_boundary) in [
                (None, None),
                (Some((0.0, 100.0)), Some((nan, "nan"))),
                (Some((5.0, 5.0)), Some((-10.0, "far left"))),
                (Some((nan, 1.0)), Some((1e9, "far right"))),
            ] {
                let chart = LineChart {
                    title: "",
                    x_label: "",
                    y_label: "",
                    series,
                    y_range,
                    phase_boundary,
                    shaded_label: phase_boundary.map(|_| "shaded"),
                };
                write_both(|path| line_chart(path, &chart));
            }
        }
    }

    #[test]
    fn degenerate_histograms_are_drawn_or_refused() {
        let nan = f64::NAN;
        let cases: [(&[f64], &[usize]); 6] = [
            (&[], &[]),
            (&[0.0], &[]),
            (&[2.0, 2.0], &[5]),
            (&[0.0, 1.0, 2.0], &[0, 0]),
            (&[nan, 1.0, 2.0, f64::INFINITY], &[4, 5, 6]),
            (&[-1e300, 1e300], &[usize::MAX]),
        ];
        for (edges, counts) in cases {
            write_both(|path| histogram(path, "returns", "return", edges, counts));
        }
        let dir = tempfile::tempdir().unwrap();
        let error = histogram(&dir.path().join("h.svg"), "t", "x", &[0.0, 1.0], &[1, 2]);
        assert!(format!("{:#}", error.unwrap_err()).contains("needs 3 edges, not 2"));
    }
}
