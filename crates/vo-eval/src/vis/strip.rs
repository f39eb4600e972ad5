//! Composing labelled panels into one image: rows of equal-height panels, a title band above
//! each panel, text drawn with plotters' bitmap backend and the DejaVu font (no system fonts).

use std::sync::Once;

use plotters::prelude::*;
use vo_data::RgbImage;

use super::colormap::ColourMap;
use super::VisError;

/// Height of the title band above each panel (pixels).
pub const TITLE_H: usize = 14;
/// Gap between panels and between rows (pixels).
pub const GAP: usize = 2;
/// Width of a scale-bar panel (pixels): the colour ramp and its end values.
pub const SCALE_BAR_W: usize = 44;
/// Title font size (pixels).
const FONT_PX: f64 = 10.0;
/// Background grey of the gaps and title bands.
const BACKGROUND: u8 = 32;

/// One labelled image of a strip, with optional text drawn over it.
#[derive(Debug, Clone, PartialEq)]
pub struct Panel {
    /// Drawn in the band above the image.
    pub title: String,
    /// The pixels, RGB in [0, 1].
    pub image: RgbImage,
    /// Text drawn on the image: (x, y of the text's top-left, text).
    pub overlay: Vec<(usize, usize, String)>,
}

impl Panel {
    /// A panel without overlay text.
    pub fn new(title: impl Into<String>, image: RgbImage) -> Self {
        Panel {
            title: title.into(),
            image,
            overlay: Vec::new(),
        }
    }
}

/// A `height`-tall scale bar for `map` from `lo` (bottom) to `hi` (top), its end values written
/// beside the ramp.
pub fn scale_bar(height: usize, (lo, hi): (f32, f32), map: ColourMap) -> Panel {
    let ramp_w = 8;
    let n = SCALE_BAR_W * height;
    let mut data = vec![BACKGROUND as f32 / 255.0; 3 * n];
    for y in 0..height {
        let t = 1.0 - y as f32 / (height.max(2) - 1) as f32;
        let c = map.at(t);
        for x in 0..ramp_w {
            for ch in 0..3 {
                data[ch * n + y * SCALE_BAR_W + x] = c[ch];
            }
        }
    }
    let text_h = FONT_PX as usize;
    Panel {
        title: "scale".into(),
        image: RgbImage {
            width: SCALE_BAR_W,
            height,
            data,
        },
        overlay: vec![
            (ramp_w + 2, 0, format_value(hi)),
            (ramp_w + 2, height.saturating_sub(text_h), format_value(lo)),
        ],
    }
}

/// A short number for a scale bar (three significant digits).
fn format_value(v: f32) -> String {
    let a = v.abs();
    if a == 0.0 {
        "0".into()
    } else if a >= 100.0 {
        format!("{v:.0}")
    } else if a >= 10.0 {
        format!("{v:.1}")
    } else if a >= 0.01 {
        format!("{v:.2}")
    } else {
        format!("{v:.0e}")
    }
}

/// The width and height of the strip that [`compose`] makes of `rows`.
pub fn strip_size(rows: &[Vec<Panel>]) -> (usize, usize) {
    let w = rows
        .iter()
        .map(|r| r.iter().map(|p| p.image.width).sum::<usize>() + GAP * r.len().saturating_sub(1))
        .max()
        .unwrap_or(0);
    let h = rows
        .iter()
        .map(|r| TITLE_H + r.iter().map(|p| p.image.height).max().unwrap_or(0))
        .sum::<usize>()
        + GAP * rows.len().saturating_sub(1);
    (w, h)
}

static FONT: Once = Once::new();

fn register_font() {
    // plotters draws no text without a registered font; DejaVu ships inside a crate.
    FONT.call_once(|| {
        let _ = plotters::style::register_font(
            "sans-serif",
            FontStyle::Normal,
            dejavu::sans::regular(),
        );
    });
}

/// Lays out `rows` left to right, top to bottom (see [`strip_size`]) with every title and
/// overlay drawn.
pub fn compose(rows: &[Vec<Panel>]) -> Result<RgbImage, VisError> {
    let (w, h) = strip_size(rows);
    if w == 0 || h == 0 {
        return Err(VisError::Empty);
    }
    let mut buf = vec![BACKGROUND; 3 * w * h];
    let mut texts: Vec<(usize, usize, String, RGBColor)> = Vec::new();
    let mut y0 = 0;
    for row in rows {
        let mut x0 = 0;
        for p in row {
            blit(&mut buf, w, &p.image, x0, y0 + TITLE_H);
            texts.push((x0 + 2, y0 + 1, p.title.clone(), RGBColor(230, 230, 230)));
            for (x, y, t) in &p.overlay {
                texts.push((x0 + x, y0 + TITLE_H + y, t.clone(), WHITE));
            }
            x0 += p.image.width + GAP;
        }
        y0 += TITLE_H + row.iter().map(|p| p.image.height).max().unwrap_or(0) + GAP;
    }
    draw_texts(&mut buf, (w, h), &texts)?;
    let n = w * h;
    let mut data = vec![0.0f32; 3 * n];
    for i in 0..n {
        for c in 0..3 {
            data[c * n + i] = buf[3 * i + c] as f32 / 255.0;
        }
    }
    Ok(RgbImage {
        width: w,
        height: h,
        data,
    })
}

/// Copies planar `img` into the interleaved `buf` (row length `w`) at (x0, y0).
fn blit(buf: &mut [u8], w: usize, img: &RgbImage, x0: usize, y0: usize) {
    let n = img.width * img.height;
    for y in 0..img.height {
        for x in 0..img.width {
            let o = 3 * ((y0 + y) * w + x0 + x);
            for c in 0..3 {
                let v = img.data[c * n + y * img.width + x];
                buf[o + c] = (v.clamp(0.0, 1.0) * 255.0).round() as u8;
            }
        }
    }
}

fn draw_texts(
    buf: &mut [u8],
    (w, h): (usize, usize),
    texts: &[(usize, usize, String, RGBColor)],
) -> Result<(), VisError> {
    register_font();
    let text_err = |e: String| VisError::Text(e);
    let root = BitMapBackend::with_buffer(buf, (w as u32, h as u32)).into_drawing_area();
    for (x, y, t, colour) in texts {
        let style = TextStyle::from(("sans-serif", FONT_PX).into_font()).color(colour);
        root.draw_text(t, &style, (*x as i32, *y as i32))
            .map_err(|e| text_err(e.to_string()))?;
    }
    root.present().map_err(|e| text_err(e.to_string()))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn solid(w: usize, h: usize, v: f32) -> RgbImage {
        RgbImage {
            width: w,
            height: h,
            data: vec![v; 3 * w * h],
        }
    }

    #[test]
    fn panels_land_where_the_layout_says_and_titles_stay_in_their_band() {
        let rows = vec![
            vec![
                Panel::new("a", solid(10, 6, 1.0)),
                Panel::new("b", solid(5, 6, 0.0)),
            ],
            vec![Panel::new("c", solid(7, 4, 0.5))],
        ];
        let (w, h) = strip_size(&rows);
        assert_eq!((w, h), (10 + GAP + 5, TITLE_H + 6 + GAP + TITLE_H + 4));
        let img = compose(&rows).unwrap();
        assert_eq!((img.width, img.height), (w, h));
        // The white panel's pixels are untouched by the text.
        for y in TITLE_H..TITLE_H + 6 {
            for x in 0..10 {
                assert_eq!(img.get(0, y, x), 1.0);
            }
        }
        // The second row's panel.
        let y2 = TITLE_H + 6 + GAP + TITLE_H;
        assert!((img.get(1, y2, 3) - 128.0 / 255.0).abs() < 1e-6);
        // A title was drawn: some pixel of the first band is brighter than the background.
        let band_max = (0..TITLE_H)
            .flat_map(|y| (0..10).map(move |x| (y, x)))
            .map(|(y, x)| img.get(0, y, x))
            .fold(0.0f32, f32::max);
        assert!(band_max > 0.5, "no title text drawn ({band_max})");
        assert!(matches!(compose(&[]), Err(VisError::Empty)));
    }

    #[test]
    fn scale_bars_run_from_low_at_the_bottom_to_high_at_the_top() {
        let p = scale_bar(40, (0.5, 2.0), ColourMap::Grey);
        assert_eq!((p.image.width, p.image.height), (SCALE_BAR_W, 40));
        assert_eq!(p.image.get(0, 0, 0), 1.0);
        assert_eq!(p.image.get(0, 39, 0), 0.0);
        let texts: Vec<&str> = p.overlay.iter().map(|o| o.2.as_str()).collect();
        assert_eq!(texts, ["2.00", "0.50"]);
        assert_eq!(format_value(123.4), "123");
        assert_eq!(format_value(0.001), "1e-3");
    }
}
