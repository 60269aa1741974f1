//! PNG line charts of a run's curves (plotters into a pixel buffer, written with `png`).

use anyhow::{Context, Result};
use plotters::prelude::*;
use plotters::style::text_anchor;
use std::path::Path;
use std::sync::Once;

static FONT: Once = Once::new();

pub(crate) fn register_font() {
    FONT.call_once(|| {
        let bytes: &'static [u8] = include_bytes!("../assets/fonts/DejaVuSans.ttf");
        let _ = plotters::style::register_font("sans-serif", FontStyle::Normal, bytes);
    });
}

/// A named series of (x, y) points, with an optional band (x, low, high) shaded around it
/// in its colour (e.g. the spread over seeds); the band has no legend entry of its own.
pub struct Series<'a> {
    pub name: &'a str,
    pub points: Vec<(f64, f64)>,
    pub band: Vec<(f64, f64, f64)>,
}

impl<'a> Series<'a> {
    /// A plain line, no band.
    pub fn line(name: &'a str, points: Vec<(f64, f64)>) -> Self {
        Series {
            name,
            points,
            band: Vec::new(),
        }
    }
}

/// Trailing moving average over `window` points.
pub fn moving_average(points: &[(f64, f64)], window: usize) -> Vec<(f64, f64)> {
    let w = window.max(1);
    let mut sum = 0.0;
    let mut out = Vec::with_capacity(points.len());
    for (i, &(x, y)) in points.iter().enumerate() {
        sum += y;
        if i >= w {
            sum -= points[i - w].1;
        }
        out.push((x, sum / (i + 1).min(w) as f64));
    }
    out
}

/// An axis tick without a spurious ".0", thousands as "k": 20000.0 → "20k", 2500 → "2.5k",
/// 0.25 → "0.25".
fn tick(x: f64) -> String {
    let trim = |s: String| {
        if s.contains('.') {
            s.trim_end_matches('0').trim_end_matches('.').to_string()
        } else {
            s
        }
    };
    if x.abs() >= 1000.0 {
        format!("{}k", trim(format!("{:.1}", x / 1000.0)))
    } else {
        trim(format!("{x:.3}"))
    }
}

/// Tableau's ten categorical colours: a plan's configurations (six in the full study) each get
/// their own line colour.
const COLORS: [RGBColor; 10] = [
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

/// Every point the series draw: their lines and both edges of their bands.
fn all_points<'s>(series: &'s [Series<'_>]) -> impl Iterator<Item = (f64, f64)> + 's {
    series.iter().flat_map(|s| {
        s.points
            .iter()
            .copied()
            .chain(s.band.iter().flat_map(|&(x, lo, hi)| [(x, lo), (x, hi)]))
    })
}

/// The corner of the plot whose box (40 % of the width, 35 % of the height) holds the fewest
/// of the series' points, so that the legend covers as little of the data as it can: learning
/// curves rise (upper left stays empty), losses fall (upper right). Ties go upper right, upper
/// left, lower right, lower left.
fn legend_corner(series: &[Series<'_>], x: (f64, f64), y: (f64, f64)) -> SeriesLabelPosition {
    let corners = [
        (SeriesLabelPosition::UpperRight, true, true),
        (SeriesLabelPosition::UpperLeft, false, true),
        (SeriesLabelPosition::LowerRight, true, false),
        (SeriesLabelPosition::LowerLeft, false, false),
    ];
    let (w, h) = (
        (x.1 - x.0).max(f64::MIN_POSITIVE),
        (y.1 - y.0).max(f64::MIN_POSITIVE),
    );
    let inside = |right: bool, upper: bool| {
        all_points(series)
            .filter(|&(px, py)| {
                let (u, v) = ((px - x.0) / w, (py - y.0) / h);
                let in_x = if right { u >= 0.6 } else { u <= 0.4 };
                let in_y = if upper { v >= 0.65 } else { v <= 0.35 };
                in_x && in_y
            })
            .count()
    };
    corners
        .iter()
        .min_by_key(|&&(_, right, upper)| inside(right, upper))
        .map_or(SeriesLabelPosition::UpperRight, |c| c.0.clone())
}

const WIDTH: u32 = 720;
const HEIGHT: u32 = 420;

/// Draws `series` into a 720×420 PNG at `path`.
pub fn line_chart(
    path: &Path,
    title: &str,
    x_label: &str,
    y_label: &str,
    series: &[Series<'_>],
) -> Result<()> {
    let buf = render(title, x_label, y_label, series)?;
    latentdrive_common::image::write_rgb_png(path, WIDTH, HEIGHT, &buf)
        .with_context(|| format!("writing {}", path.display()))?;
    Ok(())
}

/// The chart as 720×420 RGB pixels.
// Long because it is one chart's drawing calls in the order plotters needs them.
fn render(title: &str, x_label: &str, y_label: &str, series: &[Series<'_>]) -> Result<Vec<u8>> {
    register_font();
    let (w, h) = (WIDTH, HEIGHT);
    let mut buf = vec![255u8; (w * h * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut buf, (w, h)).into_drawing_area();
        root.fill(&WHITE).map_err(|e| anyhow::anyhow!("{e}"))?;
        let pts = all_points(series);
        let (mut x0, mut x1, mut y0, mut y1) = (
            f64::INFINITY,
            f64::NEG_INFINITY,
            f64::INFINITY,
            f64::NEG_INFINITY,
        );
        for (x, y) in pts {
            if x.is_finite() && y.is_finite() {
                (x0, x1, y0, y1) = (x0.min(x), x1.max(x), y0.min(y), y1.max(y));
            }
        }
        if !x0.is_finite() {
            (x0, x1, y0, y1) = (0.0, 1.0, 0.0, 1.0);
        }
        if x1 <= x0 {
            x1 = x0 + 1.0;
        }
        if y1 <= y0 {
            y1 = y0 + 1.0;
        }
        let pad = (y1 - y0) * 0.05;
        let mut chart = ChartBuilder::on(&root)
            .caption(title, ("sans-serif", 20))
            .margin(12)
            .x_label_area_size(36)
            .y_label_area_size(60)
            .build_cartesian_2d(x0..x1, (y0 - pad)..(y1 + pad))
            .map_err(|e| anyhow::anyhow!("{e}"))?;
        chart
            .configure_mesh()
            .x_label_formatter(&|x| tick(*x))
            .x_desc(x_label)
            .y_desc(y_label)
            .label_style(("sans-serif", 13))
            .draw()
            .map_err(|e| anyhow::anyhow!("{e}"))?;
        for (k, s) in series.iter().enumerate() {
            let color = COLORS[k % COLORS.len()];
            let band: Vec<(f64, f64, f64)> = s
                .band
                .iter()
                .copied()
                .filter(|b| b.0.is_finite() && b.1.is_finite() && b.2.is_finite())
                .collect();
            if band.len() > 1 {
                let outline: Vec<(f64, f64)> = band
                    .iter()
                    .map(|b| (b.0, b.1))
                    .chain(band.iter().rev().map(|b| (b.0, b.2)))
                    .collect();
                chart
                    .draw_series(std::iter::once(Polygon::new(
                        outline,
                        color.mix(0.18).filled(),
                    )))
                    .map_err(|e| anyhow::anyhow!("{e}"))?;
            }
            chart
                .draw_series(LineSeries::new(
                    s.points
                        .iter()
                        .copied()
                        .filter(|p| p.0.is_finite() && p.1.is_finite()),
                    color.stroke_width(2),
                ))
                .map_err(|e| anyhow::anyhow!("{e}"))?
                .label(s.name)
                .legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 18, y)], color.stroke_width(2))
                });
        }
        // A legend when there is more than one line, or a band to explain.
        if series.len() > 1 || series.iter().any(|s| !s.band.is_empty()) {
            chart
                .configure_series_labels()
                .position(legend_corner(series, (x0, x1), (y0 - pad, y1 + pad)))
                .background_style(WHITE.mix(0.8))
                .border_style(BLACK)
                .label_font(("sans-serif", 13))
                .draw()
                .map_err(|e| anyhow::anyhow!("{e}"))?;
        }
        root.present().map_err(|e| anyhow::anyhow!("{e}"))?;
    }
    Ok(buf)
}

/// A table of percentages drawn as coloured cells (red at 0 %, yellow at 50 %, green at
/// 100 %, grey where there is no value), each with its figure: e.g. success per track family
/// (rows) and weather (columns).
pub struct Grid<'a> {
    pub title: &'a str,
    pub rows: Vec<String>,
    pub columns: Vec<String>,
    /// `values[row][column]`, in percent.
    pub values: Vec<Vec<Option<f64>>>,
}

/// Cell size and margins of a grid chart, in pixels.
const CELL: (u32, u32) = (120, 40);
const GRID_LEFT: u32 = 130;
const GRID_TOP: u32 = 80;
/// The grid's title font size.
const TITLE_SIZE: u32 = 20;

/// The colour of a percentage: red → yellow → green.
fn heat(percent: f64) -> RGBColor {
    let t = (percent / 100.0).clamp(0.0, 1.0);
    let (r, g) = if t < 0.5 {
        (1.0, t * 2.0)
    } else {
        (2.0 - t * 2.0, 1.0)
    };
    let mix = |c: f64| (90.0 + 150.0 * c) as u8;
    RGBColor(mix(r), mix(g), 90)
}

impl Grid<'_> {
    /// The chart's size in pixels: the cells', or wider where the title needs it.
    fn size(&self) -> (u32, u32) {
        register_font();
        let title = ("sans-serif", TITLE_SIZE)
            .into_font()
            .box_size(self.title)
            .map_or(0, |(w, _)| w + 40);
        (
            (GRID_LEFT + CELL.0 * self.columns.len() as u32 + 20).max(title),
            GRID_TOP + CELL.1 * self.rows.len() as u32 + 20,
        )
    }

    /// The chart as RGB pixels of [`Grid::size`].
    fn render(&self) -> Result<Vec<u8>> {
        register_font();
        let (w, h) = self.size();
        let mut buf = vec![255u8; (w * h * 3) as usize];
        {
            let root = BitMapBackend::with_buffer(&mut buf, (w, h)).into_drawing_area();
            let err = |e: DrawingAreaErrorKind<_>| anyhow::anyhow!("{e}");
            root.fill(&WHITE).map_err(err)?;
            let centred = |size| {
                ("sans-serif", size)
                    .into_font()
                    .color(&BLACK)
                    .pos(text_anchor::Pos::new(
                        text_anchor::HPos::Center,
                        text_anchor::VPos::Center,
                    ))
            };
            root.draw(&Text::new(
                self.title,
                ((w / 2) as i32, 24),
                centred(TITLE_SIZE),
            ))
            .map_err(err)?;
            let (cw, ch) = (CELL.0 as i32, CELL.1 as i32);
            let (left, top) = (GRID_LEFT as i32, GRID_TOP as i32);
            for (j, column) in self.columns.iter().enumerate() {
                let x = left + cw * j as i32 + cw / 2;
                root.draw(&Text::new(column.as_str(), (x, top - 14), centred(15)))
                    .map_err(err)?;
            }
            for (i, row) in self.rows.iter().enumerate() {
                let y = top + ch * i as i32;
                let label =
                    ("sans-serif", 15)
                        .into_font()
                        .color(&BLACK)
                        .pos(text_anchor::Pos::new(
                            text_anchor::HPos::Right,
                            text_anchor::VPos::Center,
                        ));
                root.draw(&Text::new(row.as_str(), (left - 10, y + ch / 2), label))
                    .map_err(err)?;
                for j in 0..self.columns.len() {
                    let x = left + cw * j as i32;
                    let value = self.values.get(i).and_then(|r| r.get(j)).copied().flatten();
                    let fill = value.map_or(RGBColor(200, 200, 200), heat);
                    root.draw(&Rectangle::new(
                        [(x + 1, y + 1), (x + cw - 1, y + ch - 1)],
                        fill.filled(),
                    ))
                    .map_err(err)?;
                    let text = value.map_or("–".to_string(), |v| format!("{v:.0} %"));
                    root.draw(&Text::new(text, (x + cw / 2, y + ch / 2), centred(16)))
                        .map_err(err)?;
                }
            }
            root.present().map_err(err)?;
        }
        Ok(buf)
    }

    /// Draws the grid into a PNG at `path`.
    pub fn write(&self, path: &Path) -> Result<()> {
        let (w, h) = self.size();
        let buf = self.render()?;
        latentdrive_common::image::write_rgb_png(path, w, h, &buf)
            .with_context(|| format!("writing {}", path.display()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn moving_average_by_hand() {
        let p = [(0.0, 1.0), (1.0, 3.0), (2.0, 5.0), (3.0, 7.0)];
        assert_eq!(
            moving_average(&p, 2),
            vec![(0.0, 1.0), (1.0, 2.0), (2.0, 4.0), (3.0, 6.0)]
        );
    }

    #[test]
    fn ticks_read_like_numbers() {
        let cases = [
            (20000.0, "20k"),
            (2500.0, "2.5k"),
            (150000.0, "150k"),
            (0.0, "0"),
            (0.25, "0.25"),
            (500.0, "500"),
            (-1500.0, "-1.5k"),
        ];
        for (x, s) in cases {
            assert_eq!(tick(x), s, "{x}");
        }
    }

    #[test]
    fn ten_series_get_ten_colours() {
        for (i, a) in COLORS.iter().enumerate() {
            for b in &COLORS[i + 1..] {
                assert_ne!(a, b);
            }
        }
        assert!(COLORS.len() >= 6, "the full study plots six configurations");
    }

    #[test]
    fn the_legend_goes_where_the_curves_are_not() {
        let rising: Vec<(f64, f64)> = (0..=100)
            .map(|i| (i as f64, (i as f64 / 100.0).powi(2)))
            .collect();
        let falling: Vec<(f64, f64)> = rising.iter().map(|&(x, y)| (x, 1.0 - y)).collect();
        let corner = |p: &[(f64, f64)]| {
            legend_corner(&[Series::line("a", p.to_vec())], (0.0, 100.0), (0.0, 1.0))
        };
        assert!(matches!(corner(&rising), SeriesLabelPosition::UpperLeft));
        assert!(matches!(corner(&falling), SeriesLabelPosition::UpperRight));
        // A curve that hugs the top, like a learned policy's success, leaves the bottom right.
        let high: Vec<(f64, f64)> = (0..=100)
            .map(|i| (i as f64, 1.0 - (-(i as f64) / 5.0).exp()))
            .collect();
        assert!(matches!(corner(&high), SeriesLabelPosition::LowerRight));
    }

    #[test]
    fn a_chart_is_a_png() {
        let path = std::env::temp_dir().join(format!("ld-chart-{}.png", std::process::id()));
        line_chart(
            &path,
            "t",
            "x",
            "y",
            &[Series::line("a", vec![(0.0, 1.0), (1.0, 2.0)])],
        )
        .unwrap();
        let bytes = std::fs::read(&path).unwrap();
        assert_eq!(&bytes[1..4], b"PNG");
        std::fs::remove_file(&path).unwrap();
    }

    #[test]
    fn a_band_is_shaded_in_its_series_colour() {
        let line: Vec<(f64, f64)> = (0..=10).map(|x| (x as f64, 5.0)).collect();
        let band: Vec<(f64, f64, f64)> = (0..=10).map(|x| (x as f64, 0.0, 10.0)).collect();
        let chart = |band: Vec<(f64, f64, f64)>| {
            render(
                "t",
                "x",
                "y",
                &[Series {
                    name: "a",
                    points: line.clone(),
                    band,
                }],
            )
            .unwrap()
        };
        // Pixels tinted towards the first colour (blue: more blue than red, not white).
        let tinted = |buf: &[u8]| {
            buf.chunks_exact(3)
                .filter(|p| p[2] as i32 > p[0] as i32 + 10 && p[0] > 150)
                .count()
        };
        let (plain, shaded) = (tinted(&chart(Vec::new())), tinted(&chart(band)));
        let area = (WIDTH * HEIGHT) as usize;
        assert!(
            plain < area / 50,
            "{plain} light-blue pixels without a band"
        );
        assert!(
            shaded > area / 3,
            "{shaded} light-blue pixels with a band covering the plot"
        );
    }

    #[test]
    fn a_grid_colours_each_cell_by_its_value() {
        let grid = Grid {
            title: "success",
            rows: vec!["a".into(), "b".into()],
            columns: vec!["x".into(), "y".into()],
            values: vec![vec![Some(0.0), Some(100.0)], vec![None, Some(50.0)]],
        };
        let (w, h) = grid.size();
        let buf = grid.render().unwrap();
        assert_eq!(buf.len(), (w * h * 3) as usize);
        // The pixel near each cell's top-left corner (clear of its text) has the cell's colour.
        let at = |i: u32, j: u32| {
            let (x, y) = (GRID_LEFT + CELL.0 * j + 4, GRID_TOP + CELL.1 * i + 4);
            let k = ((y * w + x) * 3) as usize;
            RGBColor(buf[k], buf[k + 1], buf[k + 2])
        };
        assert_eq!(at(0, 0), heat(0.0));
        assert_eq!(at(0, 1), heat(100.0));
        assert_eq!(at(1, 0), RGBColor(200, 200, 200));
        assert_eq!(at(1, 1), heat(50.0));
        assert_eq!(heat(0.0), RGBColor(240, 90, 90));
        assert_eq!(heat(100.0), RGBColor(90, 240, 90));
        assert_eq!(heat(50.0), RGBColor(240, 240, 90));
    }

    #[test]
    fn a_long_title_widens_the_grid_and_is_drawn_whole() {
        let title = "best-replay trained on mix: greedy success, 3 seeds, every family and weather";
        let grid = Grid {
            title,
            rows: vec!["a".into()],
            columns: vec!["x".into()],
            values: vec![vec![Some(100.0)]],
        };
        let (w, h) = grid.size();
        assert!(w > GRID_LEFT + CELL.0 + 20, "{w} px wide");
        let buf = grid.render().unwrap();
        // Ink in the title's band: none in the outer 10 px on either side (nothing clipped).
        let dark = |x: u32, y: u32| {
            let k = ((y * w + x) * 3) as usize;
            buf[k] < 128
        };
        let inked: Vec<u32> = (0..w).filter(|&x| (8..40).any(|y| dark(x, y))).collect();
        assert!(!inked.is_empty());
        let (first, last) = (inked[0], inked[inked.len() - 1]);
        assert!(
            first >= 10 && last < w - 10,
            "title ink from {first} to {last} of {w} px"
        );
        assert!(h > GRID_TOP);
    }
}
