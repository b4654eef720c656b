//! PNG output: line plots (the loss curve, the temporal drift) and frame strips.

use std::path::Path;

use font8x8::UnicodeFonts;

/// An RGB canvas.
pub struct Canvas {
    pub width: usize,
    pub height: usize,
    pub pixels: Vec<u8>,
}

impl Canvas {
    pub fn new(width: usize, height: usize) -> Self {
        Self { width, height, pixels: vec![255; width * height * 3] }
    }

    pub fn set(&mut self, x: i64, y: i64, c: [u8; 3]) {
        if x >= 0 && y >= 0 && (x as usize) < self.width && (y as usize) < self.height {
            let i = (y as usize * self.width + x as usize) * 3;
            self.pixels[i..i + 3].copy_from_slice(&c);
        }
    }

    pub fn line(&mut self, (x0, y0): (f64, f64), (x1, y1): (f64, f64), c: [u8; 3]) {
        let steps = ((x1 - x0).abs().max((y1 - y0).abs()).ceil() as usize).max(1);
        for i in 0..=steps {
            let t = i as f64 / steps as f64;
            let (x, y) = (x0 + (x1 - x0) * t, y0 + (y1 - y0) * t);
            self.set(x.round() as i64, y.round() as i64, c);
            self.set(x.round() as i64, y.round() as i64 + 1, c);
        }
    }

    /// Text in the 8x8 font, top-left at (x, y).
    pub fn text(&mut self, x: i64, y: i64, s: &str, c: [u8; 3]) {
        for (k, ch) in s.chars().enumerate() {
            let Some(glyph) = font8x8::BASIC_FONTS.get(ch) else { continue };
            for (row, bits) in glyph.iter().enumerate() {
                for col in 0..8 {
                    if bits >> col & 1 == 1 {
                        self.set(x + (k * 8 + col) as i64, y + row as i64, c);
                    }
                }
            }
        }
    }

    /// Copies a `[3, h, w]` u8 image scaled by `scale` with its top-left at (x, y).
    pub fn blit_chw(&mut self, img: &[u8], h: usize, w: usize, x: usize, y: usize, scale: usize) {
        for yy in 0..h * scale {
            for xx in 0..w * scale {
                let (sy, sx) = (yy / scale, xx / scale);
                let c = [img[sy * w + sx], img[h * w + sy * w + sx], img[2 * h * w + sy * w + sx]];
                self.set((x + xx) as i64, (y + yy) as i64, c);
            }
        }
    }

    pub fn save(&self, path: &Path) -> std::io::Result<()> {
        let file = std::fs::File::create(path)?;
        let mut enc = png::Encoder::new(std::io::BufWriter::new(file), self.width as u32, self.height as u32);
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        let mut w = enc.write_header().map_err(std::io::Error::other)?;
        w.write_image_data(&self.pixels).map_err(std::io::Error::other)?;
        Ok(())
    }
}

pub const COLORS: [[u8; 3]; 6] =
    [[31, 119, 180], [214, 39, 40], [44, 160, 44], [255, 127, 14], [148, 103, 189], [140, 86, 75]];

/// One line of a plot.
pub struct Series<'a> {
    pub label: &'a str,
    pub points: Vec<(f64, f64)>,
}

/// A line plot with axes, tick labels and a legend; `log_y` plots on a log scale.
pub fn line_plot(
    path: &Path,
    title: &str,
    x_label: &str,
    series: &[Series],
    log_y: bool,
) -> std::io::Result<()> {
    let (w, h) = (720usize, 420usize);
    let (left, right, top, bottom) = (70.0, 20.0, 36.0, 48.0);
    let mut c = Canvas::new(w, h);
    let ty = |v: f64| if log_y { v.max(1e-12).log10() } else { v };
    let pts: Vec<(f64, f64)> =
        series.iter().flat_map(|s| s.points.iter().copied()).filter(|p| p.1.is_finite()).collect();
    if pts.is_empty() {
        c.text(20, 20, "no data", [0, 0, 0]);
        return c.save(path);
    }
    let (mut x0, mut x1) = (f64::INFINITY, f64::NEG_INFINITY);
    let (mut y0, mut y1) = (f64::INFINITY, f64::NEG_INFINITY);
    for (x, y) in &pts {
        x0 = x0.min(*x);
        x1 = x1.max(*x);
        y0 = y0.min(ty(*y));
        y1 = y1.max(ty(*y));
    }
    if x1 <= x0 {
        x1 = x0 + 1.0;
    }
    if y1 <= y0 {
        y1 = y0 + 1.0;
    }
    let pad = (y1 - y0) * 0.05;
    let (y0, y1) = (y0 - pad, y1 + pad);
    let px = |x: f64| left + (x - x0) / (x1 - x0) * (w as f64 - left - right);
    let py = |y: f64| top + (1.0 - (ty(y) - y0) / (y1 - y0)) * (h as f64 - top - bottom);
    let grey = [200, 200, 200];
    let black = [0, 0, 0];
    for k in 0..=4 {
        let yv = y0 + (y1 - y0) * k as f64 / 4.0;
        let yp = top + (1.0 - k as f64 / 4.0) * (h as f64 - top - bottom);
        c.line((left, yp), (w as f64 - right, yp), grey);
        let shown = if log_y { 10f64.powf(yv) } else { yv };
        c.text(2, yp as i64 - 4, &format!("{shown:>8.3}"), black);
        let xv = x0 + (x1 - x0) * k as f64 / 4.0;
        let xp = px(xv);
        c.line((xp, top), (xp, h as f64 - bottom), grey);
        c.text(xp as i64 - 16, (h as f64 - bottom + 8.0) as i64, &format!("{xv:.0}"), black);
    }
    c.line((left, top), (left, h as f64 - bottom), black);
    c.line((left, h as f64 - bottom), (w as f64 - right, h as f64 - bottom), black);
    c.text(left as i64, 12, title, black);
    c.text((w / 2) as i64 - 4 * x_label.len() as i64, (h as f64 - 18.0) as i64, x_label, black);
    for (i, s) in series.iter().enumerate() {
        let col = COLORS[i % COLORS.len()];
        for p in s.points.windows(2) {
            if p[0].1.is_finite() && p[1].1.is_finite() {
                c.line((px(p[0].0), py(p[0].1)), (px(p[1].0), py(p[1].1)), col);
            }
        }
        let lx = (w as f64 - right - 180.0) as i64;
        let ly = top as i64 + 6 + 12 * i as i64;
        c.line((lx as f64, ly as f64 + 3.0), (lx as f64 + 16.0, ly as f64 + 3.0), col);
        c.text(lx + 22, ly, s.label, col);
    }
    c.save(path)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_plot_is_a_readable_png() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("p.png");
        let s =
            [Series { label: "loss", points: (0..50).map(|i| (i as f64, 1.0 / (1.0 + i as f64))).collect() }];
        line_plot(&p, "loss", "step", &s, true).unwrap();
        let decoder = png::Decoder::new(std::io::BufReader::new(std::fs::File::open(&p).unwrap()));
        let reader = decoder.read_info().unwrap();
        assert_eq!((reader.info().width, reader.info().height), (720, 420));
    }
}
