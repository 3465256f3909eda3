//! fastrlap-plot: line charts as PNG with labels in a small built-in pixel font (no system
//! fonts), for the figures the command-line tools write (lap times, running minima, losses).

use std::path::Path;

use anyhow::{Context, Result};
pub use tiny_skia::Color;
use tiny_skia::{Paint, PathBuilder, Pixmap, Rect, Stroke, Transform};

/// 5x7 glyphs, one row per byte (bit 4 is the leftmost pixel).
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
        ':' => [0, 0x0C, 0x0C, 0, 0x0C, 0x0C, 0],
        '(' => [0x02, 0x04, 0x08, 0x08, 0x08, 0x04, 0x02],
        ')' => [0x08, 0x04, 0x02, 0x02, 0x02, 0x04, 0x08],
        '/' => [0, 0x01, 0x02, 0x04, 0x08, 0x10, 0],
        '%' => [0x18, 0x19, 0x02, 0x04, 0x08, 0x13, 0x03],
        '_' => [0, 0, 0, 0, 0, 0, 0x1F],
        _ => [0; 7],
    }
}

/// Draws `text` with its top-left at (x, y), each font pixel `scale` pixels wide.
pub fn text(pm: &mut Pixmap, x: f32, y: f32, text: &str, scale: f32, color: Color) {
    let mut paint = Paint::default();
    paint.set_color(color);
    for (i, c) in text.chars().enumerate() {
        let ox = x + i as f32 * 6.0 * scale;
        for (row, bits) in glyph(c).iter().enumerate() {
            for col in 0..5 {
                if bits & (0x10 >> col) != 0
                    && let Some(r) = Rect::from_xywh(
                        ox + col as f32 * scale,
                        y + row as f32 * scale,
                        scale,
                        scale,
                    )
                {
                    pm.fill_rect(r, &paint, Transform::identity(), None);
                }
            }
        }
    }
}

/// Width of `text` in pixels at `scale`.
pub fn text_width(text: &str, scale: f32) -> f32 {
    text.chars().count() as f32 * 6.0 * scale
}

/// Lines of text, each in its colour, on a white box whose top-left is (x, y): a legend
/// that reads on any background (a red line's label on a red floor included).
pub fn legend_box(pm: &mut Pixmap, x: f32, y: f32, lines: &[(String, Color)]) {
    const SCALE: f32 = 2.0;
    const ROW: f32 = 22.0;
    const PAD: f32 = 8.0;
    let width = lines
        .iter()
        .map(|(l, _)| text_width(l, SCALE))
        .fold(0.0, f32::max);
    let height = (lines.len() as f32 - 1.0).max(0.0) * ROW + 7.0 * SCALE;
    let mut paint = Paint::default();
    paint.set_color(Color::from_rgba8(255, 255, 255, 235));
    if let Some(r) = Rect::from_xywh(x, y, width + 2.0 * PAD, height + 2.0 * PAD) {
        pm.fill_rect(r, &paint, Transform::identity(), None);
    }
    for (row, (line, color)) in lines.iter().enumerate() {
        text(pm, x + PAD, y + PAD + row as f32 * ROW, line, SCALE, *color);
    }
}

/// A plot area with axes mapping data to pixels.
pub struct Chart {
    pub pm: Pixmap,
    left: f32,
    top: f32,
    width: f32,
    height: f32,
    x: (f64, f64),
    y: (f64, f64),
}

/// Round tick spacing for a range.
fn tick_step(span: f64) -> f64 {
    let raw = span / 6.0;
    let mag = 10f64.powf(raw.log10().floor());
    [1.0, 2.0, 5.0, 10.0]
        .into_iter()
        .map(|m| m * mag)
        .find(|s| *s >= raw)
        .unwrap_or(10.0 * mag)
}

impl Chart {
    pub fn new(
        title: &str,
        x_label: &str,
        y_label: &str,
        x: (f64, f64),
        y: (f64, f64),
    ) -> Result<Chart> {
        let (w, h) = (900u32, 560u32);
        let mut pm = Pixmap::new(w, h).context("chart size")?;
        pm.fill(Color::WHITE);
        let (left, top, right, bottom) = (80.0, 75.0, 30.0, 70.0);
        let mut c = Chart {
            pm,
            left,
            top,
            width: w as f32 - left - right,
            height: h as f32 - top - bottom,
            x,
            y,
        };
        text(&mut c.pm, left, 12.0, title, 3.0, Color::BLACK);
        let xl = left + c.width / 2.0 - text_width(x_label, 2.0) / 2.0;
        text(&mut c.pm, xl, h as f32 - 25.0, x_label, 2.0, Color::BLACK);
        text(&mut c.pm, 8.0, top - 22.0, y_label, 2.0, Color::BLACK);
        c.axes();
        Ok(c)
    }

    fn px(&self, x: f64, y: f64) -> (f32, f32) {
        let fx = ((x - self.x.0) / (self.x.1 - self.x.0)) as f32;
        let fy = ((y - self.y.0) / (self.y.1 - self.y.0)) as f32;
        (
            self.left + fx * self.width,
            self.top + (1.0 - fy) * self.height,
        )
    }

    fn line_px(&mut self, pts: &[(f32, f32)], color: Color, width: f32) {
        let mut pb = PathBuilder::new();
        let Some((first, rest)) = pts.split_first() else {
            return;
        };
        pb.move_to(first.0, first.1);
        for p in rest {
            pb.line_to(p.0, p.1);
        }
        if let Some(path) = pb.finish() {
            let mut paint = Paint::default();
            paint.set_color(color);
            paint.anti_alias = true;
            let stroke = Stroke {
                width,
                ..Stroke::default()
            };
            self.pm
                .stroke_path(&path, &paint, &stroke, Transform::identity(), None);
        }
    }

    fn axes(&mut self) {
        let grey = Color::from_rgba8(220, 220, 220, 255);
        let (x0, x1, y0, y1) = (self.x.0, self.x.1, self.y.0, self.y.1);
        let sx = tick_step(x1 - x0);
        let mut v = (x0 / sx).ceil() * sx;
        while v <= x1 + 1e-9 {
            let (px, _) = self.px(v, y0);
            self.line_px(&[(px, self.top), (px, self.top + self.height)], grey, 1.0);
            let label = format!("{}", (v * 100.0).round() / 100.0);
            let y = self.top + self.height + 8.0;
            text(
                &mut self.pm,
                px - text_width(&label, 2.0) / 2.0,
                y,
                &label,
                2.0,
                Color::BLACK,
            );
            v += sx;
        }
        let sy = tick_step(y1 - y0);
        let mut v = (y0 / sy).ceil() * sy;
        while v <= y1 + 1e-9 {
            let (_, py) = self.px(x0, v);
            self.line_px(&[(self.left, py), (self.left + self.width, py)], grey, 1.0);
            let label = format!("{}", (v * 100.0).round() / 100.0);
            text(
                &mut self.pm,
                self.left - 8.0 - text_width(&label, 2.0),
                py - 7.0,
                &label,
                2.0,
                Color::BLACK,
            );
            v += sy;
        }
        let (l, t, w, h) = (self.left, self.top, self.width, self.height);
        self.line_px(&[(l, t), (l, t + h), (l + w, t + h)], Color::BLACK, 2.0);
    }

    /// A polyline through data points.
    pub fn line(&mut self, pts: &[(f64, f64)], color: Color, width: f32) {
        let px: Vec<(f32, f32)> = pts.iter().map(|(x, y)| self.px(*x, *y)).collect();
        self.line_px(&px, color, width);
    }

    /// A filled band between two curves: (x, lower, upper) points in order of x.
    pub fn band(&mut self, pts: &[(f64, f64, f64)], color: Color) {
        let mut pb = PathBuilder::new();
        let Some(&(x0, _, top0)) = pts.first() else {
            return;
        };
        let (px, py) = self.px(x0, top0);
        pb.move_to(px, py);
        for &(x, _, top) in &pts[1..] {
            let (px, py) = self.px(x, top);
            pb.line_to(px, py);
        }
        for &(x, bottom, _) in pts.iter().rev() {
            let (px, py) = self.px(x, bottom);
            pb.line_to(px, py);
        }
        pb.close();
        if let Some(path) = pb.finish() {
            let mut paint = Paint::default();
            paint.set_color(color);
            paint.anti_alias = true;
            self.pm.fill_path(
                &path,
                &paint,
                tiny_skia::FillRule::Winding,
                Transform::identity(),
                None,
            );
        }
    }

    /// Dots at data points.
    pub fn dots(&mut self, pts: &[(f64, f64)], color: Color) {
        let mut paint = Paint::default();
        paint.set_color(color);
        paint.anti_alias = true;
        for (x, y) in pts {
            let (px, py) = self.px(*x, *y);
            if let Some(c) = PathBuilder::from_circle(px, py, 4.0) {
                self.pm.fill_path(
                    &c,
                    &paint,
                    tiny_skia::FillRule::Winding,
                    Transform::identity(),
                    None,
                );
            }
        }
    }

    /// A horizontal line across the plot with a label at its right end.
    pub fn level(&mut self, y: f64, label: &str, color: Color) {
        let (x0, x1) = self.x;
        self.line(&[(x0, y), (x1, y)], color, 2.0);
        let (px, py) = self.px(x1, y);
        text(
            &mut self.pm,
            px - text_width(label, 2.0) - 4.0,
            py - 18.0,
            label,
            2.0,
            color,
        );
    }

    /// A legend entry in the top-right corner, `row` from the top.
    pub fn legend(&mut self, row: usize, label: &str, color: Color) {
        let x = self.left + self.width - 250.0;
        let y = self.top + 10.0 + row as f32 * 22.0;
        self.line_px(&[(x, y + 7.0), (x + 30.0, y + 7.0)], color, 3.0);
        text(&mut self.pm, x + 40.0, y, label, 2.0, Color::BLACK);
    }

    /// A line of text in the top-left corner of the plot.
    pub fn note(&mut self, line: &str) {
        let (x, y) = (self.left + 12.0, self.top + 10.0);
        text(&mut self.pm, x, y, line, 2.0, Color::BLACK);
    }

    pub fn save(&self, path: &Path) -> Result<()> {
        self.pm
            .save_png(path)
            .with_context(|| format!("cannot write {}", path.display()))
    }
}

pub fn blue() -> Color {
    Color::from_rgba8(40, 90, 200, 255)
}
pub fn green() -> Color {
    Color::from_rgba8(30, 150, 60, 255)
}
pub fn red() -> Color {
    Color::from_rgba8(200, 40, 40, 255)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A red label on a red floor: the box behind it is white, the label's pixels red.
    #[test]
    fn a_legend_reads_on_its_own_colour() {
        let mut pm = Pixmap::new(300, 100).unwrap();
        pm.fill(red());
        legend_box(&mut pm, 4.0, 4.0, &[("best lap (7): 7.9 s".into(), red())]);
        let at = |x, y| pm.pixel(x, y).unwrap();
        let margin = at(6, 6);
        assert!(margin.red() > 240 && margin.green() > 200 && margin.blue() > 200);
        // The first glyph's top row ("b": its leftmost column) starts at the padding.
        let ink = at(12, 12);
        assert!(ink.red() > 150 && ink.green() < 100, "{ink:?}");
        let outside = at(290, 90);
        assert!(
            outside.green() < 100,
            "the rest of the picture keeps its colour"
        );
    }
}
