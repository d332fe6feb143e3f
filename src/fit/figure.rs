//! Figures drawn with `plotters` (bitmap backend, DejaVu Sans built in so no system
//! font is needed): image panels with axes, titles and colour bars, and line plots.
//! Rasters are copied into each panel's plotting area after plotters has drawn the
//! frame, so a 256² image costs a copy, not 65 536 rectangles.

use anyhow::{Result, anyhow};
use plotters::prelude::*;
use std::ops::Range;
use std::sync::Once;

/// An RGB picture, row 0 at the top.
#[derive(Debug, Clone)]
pub struct Raster {
    pub width: usize,
    pub height: usize,
    pub rgb: Vec<[u8; 3]>,
}

impl Raster {
    /// From a field with row 0 at the bottom (FITS order), through `colour`; None
    /// (no measurement) is drawn in `none`.
    pub fn from_field(
        width: usize,
        height: usize,
        value: impl Fn(usize, usize) -> Option<f64>,
        colour: &dyn Fn(f64) -> [u8; 3],
        none: [u8; 3],
    ) -> Self {
        let mut rgb = Vec::with_capacity(width * height);
        for row in 0..height {
            let y = height - 1 - row;
            for x in 0..width {
                rgb.push(value(x, y).map(colour).unwrap_or(none));
            }
        }
        Self { width, height, rgb }
    }
}

/// A colour bar: values lo..hi through `colour`, with the quantity and its unit.
pub struct ColourBar {
    pub lo: f64,
    pub hi: f64,
    pub label: String,
    pub colour: Box<dyn Fn(f64) -> [u8; 3]>,
}

/// One image with axes in physical coordinates.
pub struct ImagePanel {
    pub title: String,
    pub raster: Raster,
    pub x: Range<f64>,
    pub y: Range<f64>,
    pub x_label: String,
    pub y_label: String,
    pub bar: Option<ColourBar>,
    /// A marker (the star) in axis coordinates.
    pub marker: Option<(f64, f64)>,
}

/// A line plot on a log y axis, with an optional second series on a log right axis
/// and vertical separators (e.g. resolution levels).
pub struct LinePanel {
    pub title: String,
    pub x_label: String,
    pub left: (String, Vec<(f64, f64)>),
    pub right: Option<(String, Vec<(f64, f64)>)>,
    pub marks: Vec<(f64, String)>,
    /// A horizontal reference on the left axis (e.g. chi² = 1).
    pub reference: Option<(f64, String)>,
}

/// Bars on a linear y axis from 0, one per x = 0, 1, 2, ... (e.g. the mass per depth
/// plane), with one bar marked and an optional horizontal reference.
pub struct BarPanel {
    pub title: String,
    pub x_label: String,
    pub y_label: String,
    pub bars: Vec<f64>,
    /// The bar drawn in red (e.g. the densest plane).
    pub marked: Option<usize>,
    pub reference: Option<(f64, String)>,
}

pub enum Panel {
    Image(ImagePanel),
    Line(LinePanel),
    Bars(BarPanel),
}

const FONT: &str = "sans-serif";

fn fonts() {
    static ONCE: Once = Once::new();
    ONCE.call_once(|| {
        // The font is compiled in (the dejavu crate); registering it cannot fail for
        // a valid TrueType file, and the text would only be missing if it did.
        let _ = plotters::style::register_font(FONT, FontStyle::Normal, dejavu::sans::regular());
    });
}

fn err<E: std::fmt::Debug>(e: E) -> anyhow::Error {
    anyhow!("drawing the figure: {e:?}")
}

/// The grey ramp of the brightness panels.
pub fn grey(t: f64) -> [u8; 3] {
    let g = (t.clamp(0.0, 1.0) * 255.0).round() as u8;
    [g, g, g]
}

/// Viridis, for quantities that are not brightness (optical depth, uncertainty).
pub fn viridis(t: f64) -> [u8; 3] {
    let c = ViridisRGB.get_color(t.clamp(0.0, 1.0) as f32);
    [c.0, c.1, c.2]
}

/// Blue–white–red, white at 0, for signed quantities scaled to −1..1.
pub fn diverging(t: f64) -> [u8; 3] {
    let map = DerivedColorMap::new(&[
        RGBColor(33, 102, 172),
        RGBColor(146, 197, 222),
        RGBColor(247, 247, 247),
        RGBColor(244, 165, 130),
        RGBColor(178, 24, 43),
    ]);
    let c = map.get_color(((t.clamp(-1.0, 1.0) + 1.0) / 2.0) as f32);
    [c.0, c.1, c.2]
}

/// Draws `panels` in a grid of `cols` columns, each `cell` pixels square, under a
/// `heading`; returns the picture.
pub fn draw(
    heading: &str,
    panels: &[Panel],
    cols: usize,
    cell: (u32, u32),
) -> Result<image::RgbImage> {
    fonts();
    let cols = cols.max(1);
    let rows = panels.len().div_ceil(cols).max(1);
    let head = 36u32;
    let (w, h) = (cell.0 * cols as u32, cell.1 * rows as u32 + head);
    let mut buf = vec![255u8; (w * h * 3) as usize];
    // Where each raster goes.
    let mut blits: Vec<Blit> = vec![];
    {
        let root = BitMapBackend::with_buffer(&mut buf, (w, h)).into_drawing_area();
        root.fill(&WHITE).map_err(err)?;
        let (top, body) = root.split_vertically(head);
        top.draw(&Text::new(
            heading.to_string(),
            (10, 8),
            (FONT, 20).into_font().color(&BLACK),
        ))
        .map_err(err)?;
        let cells = body.split_evenly((rows, cols));
        for (panel, area) in panels.iter().zip(cells.iter()) {
            match panel {
                Panel::Image(p) => blits.extend(image_panel(area, p)?),
                Panel::Line(p) => line_panel(area, p)?,
                Panel::Bars(p) => bar_panel(area, p)?,
            }
        }
        root.present().map_err(err)?;
    }
    let mut img = image::RgbImage::from_raw(w, h, buf).ok_or_else(|| anyhow!("figure buffer"))?;
    for (xr, yr, r) in blits {
        let (pw, ph) = ((xr.end - xr.start).max(1), (yr.end - yr.start).max(1));
        for py in yr.clone() {
            for px in xr.clone() {
                let sx = ((px - xr.start) as usize * r.width / pw as usize).min(r.width - 1);
                let sy = ((py - yr.start) as usize * r.height / ph as usize).min(r.height - 1);
                if px >= 0 && py >= 0 && (px as u32) < w && (py as u32) < h {
                    img.put_pixel(px as u32, py as u32, image::Rgb(r.rgb[sy * r.width + sx]));
                }
            }
        }
    }
    Ok(img)
}

type Area<'a> = DrawingArea<BitMapBackend<'a>, plotters::coord::Shift>;

/// A raster and the pixel ranges of the figure it is copied into.
type Blit = (Range<i32>, Range<i32>, Raster);

fn image_panel(area: &Area, p: &ImagePanel) -> Result<Vec<Blit>> {
    let (aw, _) = area.dim_in_pixel();
    let bar_w = if p.bar.is_some() { 92 } else { 0 };
    let (left, right) = area.split_horizontally(aw.saturating_sub(bar_w));
    let mut out = vec![];
    let mut chart = ChartBuilder::on(&left)
        .caption(&p.title, (FONT, 15))
        .margin(6)
        .x_label_area_size(34)
        .y_label_area_size(46)
        .build_cartesian_2d(p.x.clone(), p.y.clone())
        .map_err(err)?;
    chart
        .configure_mesh()
        .disable_mesh()
        .x_desc(&p.x_label)
        .y_desc(&p.y_label)
        .x_labels(5)
        .y_labels(5)
        .label_style((FONT, 11))
        .axis_desc_style((FONT, 12))
        .draw()
        .map_err(err)?;
    let (xr, yr) = chart.plotting_area().get_pixel_range();
    out.push((xr.clone(), yr.clone(), p.raster.clone()));
    if let Some((mx, my)) = p.marker {
        // Drawn after the blit would overwrite it: so mark on the raster instead.
        let (fx, fy) = (
            (mx - p.x.start) / (p.x.end - p.x.start),
            (p.y.end - my) / (p.y.end - p.y.start),
        );
        if (0.0..1.0).contains(&fx) && (0.0..1.0).contains(&fy) {
            let last = out.last_mut().expect("pushed above");
            let r = &mut last.2;
            let (cx, cy) = ((fx * r.width as f64) as i64, (fy * r.height as f64) as i64);
            let arm = (r.width.max(r.height) / 24).max(2) as i64;
            for d in -arm..=arm {
                for (x, y) in [(cx + d, cy), (cx, cy + d)] {
                    if x >= 0 && y >= 0 && (x as usize) < r.width && (y as usize) < r.height {
                        r.rgb[y as usize * r.width + x as usize] = [0, 200, 0];
                    }
                }
            }
        }
    }
    if let Some(b) = &p.bar {
        let (lo, hi) = if b.hi > b.lo {
            (b.lo, b.hi)
        } else {
            (b.lo, b.lo + 1.0)
        };
        let mut bar = ChartBuilder::on(&right)
            .margin_top(28)
            .margin_bottom(40)
            .margin_right(34)
            .y_label_area_size(0)
            .right_y_label_area_size(48)
            .build_cartesian_2d(0.0..1.0, lo..hi)
            .map_err(err)?
            .set_secondary_coord(0.0..1.0, lo..hi);
        bar.configure_mesh()
            .disable_mesh()
            .disable_x_axis()
            .disable_y_axis()
            .draw()
            .map_err(err)?;
        bar.configure_secondary_axes()
            .y_desc(&b.label)
            .y_labels(6)
            .label_style((FONT, 11))
            .axis_desc_style((FONT, 12))
            .draw()
            .map_err(err)?;
        let (xr, yr) = bar.plotting_area().get_pixel_range();
        let hpx = (yr.end - yr.start).max(2) as usize;
        let rgb = (0..hpx)
            .map(|r| (b.colour)(hi - (hi - lo) * r as f64 / (hpx - 1) as f64))
            .collect();
        out.push((
            xr,
            yr,
            Raster {
                width: 1,
                height: hpx,
                rgb,
            },
        ));
    }
    Ok(out)
}

fn log_range(values: impl Iterator<Item = f64>) -> Range<f64> {
    let (mut lo, mut hi) = (f64::INFINITY, 0.0f64);
    for v in values.filter(|v| v.is_finite() && *v > 0.0) {
        lo = lo.min(v);
        hi = hi.max(v);
    }
    if !(lo.is_finite() && hi > 0.0) {
        return 0.1..10.0;
    }
    if hi <= lo * 1.01 {
        return lo / 2.0..hi * 2.0;
    }
    lo / 1.5..hi * 1.5
}

fn line_panel(area: &Area, p: &LinePanel) -> Result<()> {
    // A log axis's ticks fall between decades as 9.9999999e-6: two significant digits.
    fn log_tick(v: f64) -> String {
        if v != 0.0 && !(1e-3..1e4).contains(&v.abs()) {
            format!("{v:.0e}")
        } else {
            // Two significant digits, printed plainly (0.001, 0.15, 2500).
            let s = format!("{v:.1e}");
            format!("{}", s.parse::<f64>().unwrap_or(v))
        }
    }
    let xmax = p.left.1.iter().map(|q| q.0).fold(1.0f64, f64::max).max(1.0);
    let ly = log_range(
        p.left
            .1
            .iter()
            .map(|q| q.1)
            .chain(p.reference.iter().map(|r| r.0)),
    );
    let ry = log_range(p.right.iter().flat_map(|r| r.1.iter().map(|q| q.1)));
    let mut chart = ChartBuilder::on(area)
        .caption(&p.title, (FONT, 15))
        .margin(8)
        .x_label_area_size(34)
        .y_label_area_size(56)
        .right_y_label_area_size(if p.right.is_some() { 56 } else { 0 })
        .build_cartesian_2d(0.0..xmax, ly.clone().log_scale())
        .map_err(err)?
        .set_secondary_coord(0.0..xmax, ry.log_scale());
    chart
        .configure_mesh()
        .x_desc(&p.x_label)
        .y_desc(&p.left.0)
        .y_label_formatter(&|v| log_tick(*v))
        .label_style((FONT, 11))
        .axis_desc_style((FONT, 12))
        .light_line_style(WHITE.mix(0.0))
        .draw()
        .map_err(err)?;
    if let Some((name, _)) = &p.right {
        chart
            .configure_secondary_axes()
            .y_desc(name)
            .y_label_formatter(&|v| log_tick(*v))
            .label_style((FONT, 11))
            .axis_desc_style((FONT, 12))
            .draw()
            .map_err(err)?;
    }
    for (x, label) in &p.marks {
        chart
            .draw_series(LineSeries::new(
                [(*x, ly.start), (*x, ly.end)],
                BLACK.mix(0.3),
            ))
            .map_err(err)?;
        chart
            .draw_series([Text::new(
                label.clone(),
                (*x + 0.3, ly.end / 1.3),
                (FONT, 11).into_font(),
            )])
            .map_err(err)?;
    }
    if let Some((v, label)) = &p.reference {
        chart
            .draw_series(LineSeries::new([(0.0, *v), (xmax, *v)], BLACK.mix(0.5)))
            .map_err(err)?
            .label(label.clone())
            .legend(|(x, y)| PathElement::new([(x, y), (x + 18, y)], BLACK.mix(0.5)));
    }
    let blue = RGBColor(33, 102, 172);
    chart
        .draw_series(LineSeries::new(
            p.left.1.iter().copied().filter(|q| q.1 > 0.0),
            blue.stroke_width(2),
        ))
        .map_err(err)?
        .label(p.left.0.clone())
        .legend(move |(x, y)| PathElement::new([(x, y), (x + 18, y)], blue.stroke_width(2)));
    if let Some((name, pts)) = &p.right {
        let red = RGBColor(178, 24, 43);
        chart
            .draw_secondary_series(LineSeries::new(
                pts.iter().copied().filter(|q| q.1 > 0.0),
                red.stroke_width(2),
            ))
            .map_err(err)?
            .label(format!("{name} (right axis)"))
            .legend(move |(x, y)| PathElement::new([(x, y), (x + 18, y)], red.stroke_width(2)));
    }
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::UpperRight)
        .label_font((FONT, 11))
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK.mix(0.4))
        .draw()
        .map_err(err)?;
    Ok(())
}

fn bar_panel(area: &Area, p: &BarPanel) -> Result<()> {
    let len = p.bars.len().max(1) as f64;
    let top = p
        .bars
        .iter()
        .copied()
        .chain(p.reference.iter().map(|r| r.0))
        .filter(|v| v.is_finite())
        .fold(0.0f64, f64::max);
    let top = if top > 0.0 { 1.1 * top } else { 1.0 };
    let mut chart = ChartBuilder::on(area)
        .caption(&p.title, (FONT, 15))
        .margin(8)
        .x_label_area_size(34)
        .y_label_area_size(64)
        .build_cartesian_2d(-0.5..len - 0.5, 0.0..top)
        .map_err(err)?;
    chart
        .configure_mesh()
        .x_desc(&p.x_label)
        .y_desc(&p.y_label)
        .label_style((FONT, 11))
        .axis_desc_style((FONT, 12))
        .light_line_style(WHITE.mix(0.0))
        .draw()
        .map_err(err)?;
    let blue = RGBColor(33, 102, 172);
    let red = RGBColor(178, 24, 43);
    chart
        .draw_series(p.bars.iter().enumerate().map(|(k, &v)| {
            let c = if p.marked == Some(k) { red } else { blue };
            let x = k as f64;
            Rectangle::new([(x - 0.4, 0.0), (x + 0.4, v.max(0.0))], c.filled())
        }))
        .map_err(err)?;
    if let Some((v, label)) = &p.reference {
        chart
            .draw_series(LineSeries::new(
                [(-0.5, *v), (len - 0.5, *v)],
                BLACK.mix(0.6).stroke_width(1),
            ))
            .map_err(err)?
            .label(label.clone())
            .legend(|(x, y)| PathElement::new([(x, y), (x + 18, y)], BLACK.mix(0.6)));
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::UpperRight)
            .label_font((FONT, 11))
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK.mix(0.4))
            .draw()
            .map_err(err)?;
    }
    Ok(())
}

/// Standard base64 (RFC 4648, with padding), for data: URIs.
pub fn base64(bytes: &[u8]) -> String {
    const A: &[u8; 64] = b"ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789+/";
    let mut out = String::with_capacity(bytes.len().div_ceil(3) * 4);
    for c in bytes.chunks(3) {
        let v = (c[0] as u32) << 16
            | (*c.get(1).unwrap_or(&0) as u32) << 8
            | *c.get(2).unwrap_or(&0) as u32;
        for k in 0..4 {
            if k <= c.len() {
                out.push(A[(v >> (18 - 6 * k) & 63) as usize] as char);
            } else {
                out.push('=');
            }
        }
    }
    out
}

/// A PNG as a data: URI.
pub fn png_data_uri(img: &image::RgbImage) -> Result<String> {
    let mut bytes = vec![];
    image::DynamicImage::ImageRgb8(img.clone())
        .write_to(
            &mut std::io::Cursor::new(&mut bytes),
            image::ImageFormat::Png,
        )
        .map_err(|e| anyhow!("encoding a PNG: {e}"))?;
    Ok(format!("data:image/png;base64,{}", base64(&bytes)))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn base64_matches_rfc4648_vectors() {
        for (i, o) in [
            ("", ""),
            ("f", "Zg=="),
            ("fo", "Zm8="),
            ("foo", "Zm9v"),
            ("foob", "Zm9vYg=="),
            ("fooba", "Zm9vYmE="),
            ("foobar", "Zm9vYmFy"),
        ] {
            assert_eq!(base64(i.as_bytes()), o);
        }
    }

    /// The marked bar is red and as tall as its value says: the bar of value 2 is
    /// twice the height of the bars of value 1 (linear axis from 0).
    #[test]
    fn a_bar_panel_draws_its_bars_to_scale() {
        let panel = Panel::Bars(BarPanel {
            title: "mass per plane".into(),
            x_label: "z".into(),
            y_label: "mass".into(),
            bars: vec![1.0, 1.0, 2.0, 1.0],
            marked: Some(2),
            reference: None,
        });
        let img = draw("bars", &[panel], 1, (400, 300)).unwrap();
        let is = |p: &image::Rgb<u8>, c: [u8; 3]| p.0 == c;
        let height = |c: [u8; 3]| {
            (0..img.width())
                .map(|x| {
                    (0..img.height())
                        .filter(|&y| is(img.get_pixel(x, y), c))
                        .count()
                })
                .max()
                .unwrap()
        };
        let (red, blue) = (height([178, 24, 43]), height([33, 102, 172]));
        assert!(red > 50, "{red}");
        assert!(
            (red as f64 / blue as f64 - 2.0).abs() < 0.05,
            "{red} {blue}"
        );
    }

    #[test]
    fn a_figure_has_its_rasters_and_its_text() {
        // A red panel with a bar: the red lands inside, and text (dark pixels) is
        // drawn, so the font works without any system font.
        let raster = Raster {
            width: 2,
            height: 2,
            rgb: vec![[255, 0, 0]; 4],
        };
        let panel = Panel::Image(ImagePanel {
            title: "T".into(),
            raster,
            x: 0.0..1.0,
            y: 0.0..1.0,
            x_label: "x".into(),
            y_label: "y".into(),
            bar: Some(ColourBar {
                lo: 0.0,
                hi: 1.0,
                label: "v".into(),
                colour: Box::new(grey),
            }),
            marker: None,
        });
        let img = draw("heading", &[panel], 1, (400, 300)).unwrap();
        let red = img.pixels().filter(|p| p.0 == [255, 0, 0]).count();
        let dark = img.pixels().filter(|p| p.0.iter().all(|&c| c < 60)).count();
        assert!(red > 100 * 100, "{red} red pixels");
        assert!(dark > 200, "{dark} dark pixels: no text or axes?");
        // The heading row (top 36 px) holds text, so the font rendered.
        let head_dark = (0..36)
            .flat_map(|y| (0..400).map(move |x| (x, y)))
            .filter(|&(x, y)| img.get_pixel(x, y).0[0] < 100)
            .count();
        assert!(head_dark > 20, "{head_dark}");
    }
}
