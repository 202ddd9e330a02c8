//! Small PNG charts without a plotting stack: a bar chart (the dataset return histogram) and a line
//! chart (learning curves), with axis labels in a built-in 5×7 pixel font.

use crate::dataset::format::write_atomically;
use std::path::Path;

const WIDTH: usize = 640;
const HEIGHT: usize = 400;
/// Plot area margins: left, right, top, bottom.
const MARGIN: (usize, usize, usize, usize) = (70, 20, 40, 50);
const BACKGROUND: [u8; 3] = [255, 255, 255];
const INK: [u8; 3] = [40, 40, 40];
const GRID: [u8; 3] = [225, 225, 225];
/// Series colours, in order.
pub const PALETTE: [[u8; 3]; 4] = [[31, 119, 180], [214, 39, 40], [44, 160, 44], [255, 127, 14]];

/// A white RGB image with a plot area mapped from data coordinates.
struct Canvas {
    pixels: Vec<u8>,
    x_range: (f64, f64),
    y_range: (f64, f64),
}

impl Canvas {
    fn new(
        title: &str,
        x_label: &str,
        y_label: &str,
        x_range: (f64, f64),
        y_range: (f64, f64),
    ) -> Self {
        let widen = |(lo, hi): (f64, f64)| if hi > lo { (lo, hi) } else { (lo - 0.5, hi + 0.5) };
        let mut canvas = Canvas {
            pixels: BACKGROUND.repeat(WIDTH * HEIGHT),
            x_range: widen(x_range),
            y_range: widen(y_range),
        };
        let (left, right, top, bottom) = MARGIN;
        let (x0, x1, y0, y1) = (left, WIDTH - right, top, HEIGHT - bottom);
        for i in 0..=4 {
            let fraction = i as f64 / 4.0;
            let y = y1 - ((y1 - y0) as f64 * fraction) as usize;
            canvas.line((x0, y), (x1, y), GRID);
            let value = canvas.y_range.0 + (canvas.y_range.1 - canvas.y_range.0) * fraction;
            let text = tick(value);
            canvas.text(x0.saturating_sub(8 + 6 * text.len()), y - 3, &text, 1, INK);
            let x = x0 + ((x1 - x0) as f64 * fraction) as usize;
            let value = canvas.x_range.0 + (canvas.x_range.1 - canvas.x_range.0) * fraction;
            let text = tick(value);
            canvas.text(x.saturating_sub(3 * text.len()), y1 + 8, &text, 1, INK);
        }
        canvas.line((x0, y0), (x0, y1), INK);
        canvas.line((x0, y1), (x1, y1), INK);
        canvas.text(WIDTH / 2 - 6 * title.len(), 12, title, 2, INK);
        canvas.text(WIDTH / 2 - 3 * x_label.len(), HEIGHT - 20, x_label, 1, INK);
        canvas.text(4, top - 16, y_label, 1, INK);
        canvas
    }

    /// Data coordinates to pixels.
    fn to_pixel(&self, x: f64, y: f64) -> (usize, usize) {
        let (left, right, top, bottom) = MARGIN;
        let fx = (x - self.x_range.0) / (self.x_range.1 - self.x_range.0);
        let fy = (y - self.y_range.0) / (self.y_range.1 - self.y_range.0);
        let px = left as f64 + fx.clamp(0.0, 1.0) * (WIDTH - left - right) as f64;
        let py = (HEIGHT - bottom) as f64 - fy.clamp(0.0, 1.0) * (HEIGHT - top - bottom) as f64;
        (px.round() as usize, py.round() as usize)
    }

    fn set(&mut self, x: usize, y: usize, colour: [u8; 3]) {
        if x < WIDTH && y < HEIGHT {
            self.pixels[3 * (y * WIDTH + x)..3 * (y * WIDTH + x) + 3].copy_from_slice(&colour);
        }
    }

    fn line(&mut self, from: (usize, usize), to: (usize, usize), colour: [u8; 3]) {
        let (dx, dy) = (to.0 as f64 - from.0 as f64, to.1 as f64 - from.1 as f64);
        let steps = dx.abs().max(dy.abs()).max(1.0) as usize;
        for i in 0..=steps {
            let t = i as f64 / steps as f64;
            self.set(
                (from.0 as f64 + dx * t).round() as usize,
                (from.1 as f64 + dy * t).round() as usize,
                colour,
            );
        }
    }

    fn rect(&mut self, (x0, y0): (usize, usize), (x1, y1): (usize, usize), colour: [u8; 3]) {
        for y in y0.min(y1)..=y0.max(y1) {
            for x in x0.min(x1)..=x0.max(x1) {
                self.set(x, y, colour);
            }
        }
    }

    /// Draws `text` with its top-left corner at (x, y), each font pixel `scale`² image pixels.
    fn text(&mut self, x: usize, y: usize, text: &str, scale: usize, colour: [u8; 3]) {
        for (i, c) in text.chars().enumerate() {
            for (row, bits) in glyph(c).iter().enumerate() {
                for col in 0..5 {
                    if bits & (0x10 >> col) != 0 {
                        let (px, py) = (x + (6 * i + col) * scale, y + row * scale);
                        self.rect((px, py), (px + scale - 1, py + scale - 1), colour);
                    }
                }
            }
        }
    }

    fn save(&self, path: &Path) -> anyhow::Result<()> {
        let mut bytes = Vec::new();
        {
            let mut encoder = png::Encoder::new(&mut bytes, WIDTH as u32, HEIGHT as u32);
            encoder.set_color(png::ColorType::Rgb);
            encoder.set_depth(png::BitDepth::Eight);
            encoder.write_header()?.write_image_data(&self.pixels)?;
        }
        write_atomically(path, &bytes)
    }
}

/// A tick label: short and readable.
fn tick(value: f64) -> String {
    if value.abs() >= 10_000.0 {
        format!("{:.0}K", value / 1000.0)
    } else if value.fract().abs() < 1e-9 || value.abs() >= 100.0 {
        format!("{value:.0}")
    } else {
        format!("{value:.2}")
    }
}

/// Writes a bar chart: bar `i` spans [edges[i], edges[i] + width) with height counts[i].
pub fn bar_chart(
    path: &Path,
    title: &str,
    x_label: &str,
    edges: &[f64],
    width: f64,
    counts: &[usize],
) -> anyhow::Result<()> {
    let x_range = (edges.first().copied().unwrap_or(0.0), edges.last().map_or(1.0, |e| e + width));
    let most = counts.iter().copied().max().unwrap_or(0).max(1);
    let mut canvas = Canvas::new(title, x_label, "episodes", x_range, (0.0, most as f64));
    for (edge, &count) in edges.iter().zip(counts) {
        let (x0, y0) = canvas.to_pixel(*edge, count as f64);
        let (x1, y1) = canvas.to_pixel(edge + width, 0.0);
        if count > 0 {
            canvas.rect((x0 + 1, y0), (x1.saturating_sub(1).max(x0 + 1), y1 - 1), PALETTE[0]);
        }
    }
    canvas.save(path)
}

/// Writes a line chart of named series of (x, y) points, with a legend.
pub fn line_chart(
    path: &Path,
    title: &str,
    x_label: &str,
    y_label: &str,
    series: &[(&str, Vec<(f64, f64)>)],
) -> anyhow::Result<()> {
    let points = || series.iter().flat_map(|(_, p)| p.iter());
    let range = |f: fn(&(f64, f64)) -> f64| {
        points()
            .map(f)
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| (lo.min(v), hi.max(v)))
    };
    let (x_range, y_range) = match points().next() {
        Some(_) => (range(|p| p.0), range(|p| p.1)),
        None => ((0.0, 1.0), (0.0, 1.0)),
    };
    let mut canvas = Canvas::new(title, x_label, y_label, x_range, y_range);
    for (i, (name, points)) in series.iter().enumerate() {
        let colour = PALETTE[i % PALETTE.len()];
        for pair in points.windows(2) {
            canvas.line(
                canvas.to_pixel(pair[0].0, pair[0].1),
                canvas.to_pixel(pair[1].0, pair[1].1),
                colour,
            );
        }
        for &(x, y) in points {
            let (px, py) = canvas.to_pixel(x, y);
            canvas.rect((px.saturating_sub(2), py.saturating_sub(2)), (px + 2, py + 2), colour);
        }
        let legend_y = MARGIN.2 + 8 + 12 * i;
        canvas.rect((MARGIN.0 + 10, legend_y), (MARGIN.0 + 22, legend_y + 6), colour);
        canvas.text(MARGIN.0 + 28, legend_y, name, 1, INK);
    }
    canvas.save(path)
}

/// The 5×7 glyph of `c` (rows top-down, bit 4 leftmost); lowercase draws as uppercase, unknown
/// characters as blanks.
fn glyph(c: char) -> [u8; 7] {
    match c.to_ascii_uppercase() {
        '0' => [0x0E, 0x11, 0x13, 0x15, 0x19, 0x11, 0x0E],
        '1' => [0x04, 0x0C, 0x04, 0x04, 0x04, 0x04, 0x0E],
        '2' => [0x0E, 0x11, 0x01, 0x02, 0x04, 0x08, 0x1F],
        '3' => [0x1F, 0x02, 0x04, 0x02, 0x01, 0x11, 0x0E],
        '4' => [0x02, 0x06, 0x0A, 0x12, 0x1F, 0x02, 0x02],
        '5' => [0x1F, 0x10, 0x1E, 0x01, 0x01, 0x11, 0x0E],
        '6' => [0x06, 0x08, 0x10, 0x1E, 0x11, 0x11, 0x0E],
        '7' => [0x1F, 0x01, 0x02, 0x04, 0x08, 0x08, 0x08],
        '8' => [0x0E, 0x11, 0x11, 0x0E, 0x11, 0x11, 0x0E],
        '9' => [0x0E, 0x11, 0x11, 0x0F, 0x01, 0x02, 0x0C],
        'A' => [0x0E, 0x11, 0x11, 0x1F, 0x11, 0x11, 0x11],
        'B' => [0x1E, 0x11, 0x11, 0x1E, 0x11, 0x11, 0x1E],
        'C' => [0x0E, 0x11, 0x10, 0x10, 0x10, 0x11, 0x0E],
        'D' => [0x1C, 0x12, 0x11, 0x11, 0x11, 0x12, 0x1C],
        'E' => [0x1F, 0x10, 0x10, 0x1E, 0x10, 0x10, 0x1F],
        'F' => [0x1F, 0x10, 0x10, 0x1E, 0x10, 0x10, 0x10],
        'G' => [0x0E, 0x11, 0x10, 0x17, 0x11, 0x11, 0x0F],
        'H' => [0x11, 0x11, 0x11, 0x1F, 0x11, 0x11, 0x11],
        'I' => [0x0E, 0x04, 0x04, 0x04, 0x04, 0x04, 0x0E],
        'J' => [0x07, 0x02, 0x02, 0x02, 0x02, 0x12, 0x0C],
        'K' => [0x11, 0x12, 0x14, 0x18, 0x14, 0x12, 0x11],
        'L' => [0x10, 0x10, 0x10, 0x10, 0x10, 0x10, 0x1F],
        'M' => [0x11, 0x1B, 0x15, 0x15, 0x11, 0x11, 0x11],
        'N' => [0x11, 0x11, 0x19, 0x15, 0x13, 0x11, 0x11],
        'O' => [0x0E, 0x11, 0x11, 0x11, 0x11, 0x11, 0x0E],
        'P' => [0x1E, 0x11, 0x11, 0x1E, 0x10, 0x10, 0x10],
        'Q' => [0x0E, 0x11, 0x11, 0x11, 0x15, 0x12, 0x0D],
        'R' => [0x1E, 0x11, 0x11, 0x1E, 0x14, 0x12, 0x11],
        'S' => [0x0F, 0x10, 0x10, 0x0E, 0x01, 0x01, 0x1E],
        'T' => [0x1F, 0x04, 0x04, 0x04, 0x04, 0x04, 0x04],
        'U' => [0x11, 0x11, 0x11, 0x11, 0x11, 0x11, 0x0E],
        'V' => [0x11, 0x11, 0x11, 0x11, 0x11, 0x0A, 0x04],
        'W' => [0x11, 0x11, 0x11, 0x15, 0x15, 0x15, 0x0A],
        'X' => [0x11, 0x11, 0x0A, 0x04, 0x0A, 0x11, 0x11],
        'Y' => [0x11, 0x11, 0x11, 0x0A, 0x04, 0x04, 0x04],
        'Z' => [0x1F, 0x01, 0x02, 0x04, 0x08, 0x10, 0x1F],
        '.' => [0, 0, 0, 0, 0, 0x0C, 0x0C],
        ',' => [0, 0, 0, 0, 0x0C, 0x04, 0x08],
        '-' => [0, 0, 0, 0x1F, 0, 0, 0],
        '+' => [0, 0x04, 0x04, 0x1F, 0x04, 0x04, 0],
        '=' => [0, 0, 0x1F, 0, 0x1F, 0, 0],
        '_' => [0, 0, 0, 0, 0, 0, 0x1F],
        '%' => [0x18, 0x19, 0x02, 0x04, 0x08, 0x13, 0x03],
        ':' => [0, 0x0C, 0x0C, 0, 0x0C, 0x0C, 0],
        '/' => [0, 0x01, 0x02, 0x04, 0x08, 0x10, 0],
        '(' => [0x02, 0x04, 0x08, 0x08, 0x08, 0x04, 0x02],
        ')' => [0x08, 0x04, 0x02, 0x02, 0x02, 0x04, 0x08],
        _ => [0; 7],
    }
}
