//! Images: PNG (8- or 16-bit) and JPEG → f32 RGB planar in [0, 1] (the format is read from the
//! content, so a JPEG named `.png` still decodes; issue 20), resizing (area average when shrinking, bilinear with
//! half-pixel centres when enlarging), crop and flip; 16-bit depth PNGs (value = depth·256,
//! 0 = no value, docs/protocols.md §8).

use std::path::{Path, PathBuf};

use crate::error::{DataError, Result};

/// An RGB image, planar C×H×W (`data[c*h*w + y*w + x]`), values in [0, 1].
#[derive(Debug, Clone, PartialEq)]
pub struct RgbImage {
    /// Width in pixels.
    pub width: usize,
    /// Height in pixels.
    pub height: usize,
    /// Planar channel data, length 3·H·W.
    pub data: Vec<f32>,
}

/// A depth map in metres, row-major H×W; 0 means "no value".
#[derive(Debug, Clone, PartialEq)]
pub struct DepthMap {
    /// Width in pixels.
    pub width: usize,
    /// Height in pixels.
    pub height: usize,
    /// Row-major depths, length H·W.
    pub data: Vec<f32>,
}

impl DepthMap {
    /// An all-empty (zero) map.
    pub fn zeros(height: usize, width: usize) -> Self {
        DepthMap {
            width,
            height,
            data: vec![0.0; height * width],
        }
    }

    /// Depth at (row y, column x).
    pub fn get(&self, y: usize, x: usize) -> f32 {
        self.data[y * self.width + x]
    }
}

fn image_err(path: &Path, e: impl std::fmt::Display) -> DataError {
    DataError::Image {
        path: path.to_path_buf(),
        msg: e.to_string(),
    }
}

fn open_image(path: &Path) -> Result<image::DynamicImage> {
    let reader = image::ImageReader::open(path).map_err(|e| DataError::io(path, e))?;
    let reader = reader
        .with_guessed_format()
        .map_err(|e| DataError::io(path, e))?;
    reader.decode().map_err(|e| image_err(path, e))
}

/// The (width, height) of an image file, read from its header only.
pub fn image_size(path: &Path) -> Result<(usize, usize)> {
    let reader = image::ImageReader::open(path).map_err(|e| DataError::io(path, e))?;
    let reader = reader
        .with_guessed_format()
        .map_err(|e| DataError::io(path, e))?;
    let (w, h) = reader.into_dimensions().map_err(|e| match e {
        image::ImageError::IoError(io) => DataError::io(path, io),
        other => image_err(path, other),
    })?;
    Ok((w as usize, h as usize))
}

/// File extensions (lower case) of the frame formats vo decodes, in the order a numbered frame
/// folder is searched.
pub const FRAME_EXTENSIONS: [&str; 3] = ["png", "jpg", "jpeg"];

/// Whether `path`'s extension (any case) is one of [`FRAME_EXTENSIONS`].
pub fn is_frame_file(path: &Path) -> bool {
    path.extension()
        .and_then(|x| x.to_str())
        .is_some_and(|x| FRAME_EXTENSIONS.contains(&x.to_ascii_lowercase().as_str()))
}

/// The extension of the numbered frames in `dir`: the first of [`FRAME_EXTENSIONS`] under which
/// `dir/<stem>.<ext>` exists (`stem` = the first frame's name), `png` when none does (so that the
/// "no frames" error names the format KITTI ships).
pub fn frame_extension(dir: &Path, stem: &str) -> &'static str {
    FRAME_EXTENSIONS
        .into_iter()
        .find(|ext| dir.join(format!("{stem}.{ext}")).is_file())
        .unwrap_or("png")
}

/// `path` when it exists, else the same name with the first other frame extension that exists
/// (test lists name KITTI's `.png`; users often store the frames as JPEG), else `path`.
pub fn existing_frame_path(path: PathBuf) -> PathBuf {
    if path.exists() {
        return path;
    }
    let found = FRAME_EXTENSIONS
        .into_iter()
        .map(|ext| path.with_extension(ext))
        .find(|p| p.is_file());
    found.unwrap_or(path)
}

/// Decodes a PNG (grey, RGB or RGBA, 8 or 16 bit; 16-bit values are scaled by 1/65535) or a JPEG
/// (grey or RGB) into planar RGB in [0, 1].
pub fn load_rgb(path: &Path) -> Result<RgbImage> {
    let img = open_image(path)?;
    let (w, h) = (img.width() as usize, img.height() as usize);
    let mut data = vec![0.0f32; 3 * w * h];
    let (r, rest) = data.split_at_mut(w * h);
    let (g, b) = rest.split_at_mut(w * h);
    // KITTI frames are 8-bit RGB: convert straight to planar without an interleaved f32 copy.
    if let image::DynamicImage::ImageRgb8(buf) = &img {
        const INV: f32 = 1.0 / 255.0;
        for (i, px) in buf.as_raw().chunks_exact(3).enumerate() {
            r[i] = px[0] as f32 * INV;
            g[i] = px[1] as f32 * INV;
            b[i] = px[2] as f32 * INV;
        }
    } else {
        for (i, px) in img.to_rgb32f().as_raw().chunks_exact(3).enumerate() {
            r[i] = px[0];
            g[i] = px[1];
            b[i] = px[2];
        }
    }
    Ok(RgbImage {
        width: w,
        height: h,
        data,
    })
}

impl RgbImage {
    /// Planar RGB in [0, 1] from interleaved 8-bit RGB (`rgb24`, e.g. a decoded video frame);
    /// `None` when `bytes` is not 3·`width`·`height` long.
    pub fn from_rgb24(width: usize, height: usize, bytes: &[u8]) -> Option<RgbImage> {
        if bytes.len() != 3 * width * height {
            return None;
        }
        const INV: f32 = 1.0 / 255.0;
        let n = width * height;
        let mut data = vec![0.0f32; 3 * n];
        for (i, px) in bytes.chunks_exact(3).enumerate() {
            for c in 0..3 {
                data[c * n + i] = px[c] as f32 * INV;
            }
        }
        Some(RgbImage {
            width,
            height,
            data,
        })
    }
}

/// The frames of one sequence, all one size: image files decoded on demand, or frames already in
/// memory (a decoded video). Predictors take any source, so `vo infer` treats both alike.
pub trait FrameSource: Sync {
    /// Number of frames.
    fn frame_count(&self) -> usize;
    /// What frame `i` is called in messages (its file, or the video and frame time).
    fn frame_name(&self, i: usize) -> String;
    /// The (width, height) of frame `i`, cheaply where possible (a file's header).
    fn frame_size(&self, i: usize) -> Result<(usize, usize)>;
    /// Frame `i`, decoded.
    fn frame(&self, i: usize) -> Result<RgbImage>;
}

impl FrameSource for [PathBuf] {
    fn frame_count(&self) -> usize {
        self.len()
    }
    fn frame_name(&self, i: usize) -> String {
        self[i].display().to_string()
    }
    fn frame_size(&self, i: usize) -> Result<(usize, usize)> {
        image_size(&self[i])
    }
    fn frame(&self, i: usize) -> Result<RgbImage> {
        load_rgb(&self[i])
    }
}

impl FrameSource for [RgbImage] {
    fn frame_count(&self) -> usize {
        self.len()
    }
    fn frame_name(&self, i: usize) -> String {
        format!("frame {i}")
    }
    fn frame_size(&self, i: usize) -> Result<(usize, usize)> {
        Ok((self[i].width, self[i].height))
    }
    fn frame(&self, i: usize) -> Result<RgbImage> {
        Ok(self[i].clone())
    }
}

/// A vector of frames is its slice (so `&Vec<_>` is a `&dyn FrameSource`; a slice is unsized).
impl<T> FrameSource for Vec<T>
where
    [T]: FrameSource,
    T: Sync,
{
    fn frame_count(&self) -> usize {
        self.as_slice().frame_count()
    }
    fn frame_name(&self, i: usize) -> String {
        self.as_slice().frame_name(i)
    }
    fn frame_size(&self, i: usize) -> Result<(usize, usize)> {
        self.as_slice().frame_size(i)
    }
    fn frame(&self, i: usize) -> Result<RgbImage> {
        self.as_slice().frame(i)
    }
}

/// Writes a planar RGB image as an 8-bit PNG (values clamped to [0, 1]).
pub fn save_rgb(path: &Path, img: &RgbImage) -> Result<()> {
    let (w, h) = (img.width, img.height);
    let mut raw = vec![0u8; 3 * w * h];
    for i in 0..w * h {
        for c in 0..3 {
            raw[3 * i + c] = (img.data[c * w * h + i].clamp(0.0, 1.0) * 255.0).round() as u8;
        }
    }
    let buf = image::RgbImage::from_raw(w as u32, h as u32, raw)
        .ok_or_else(|| image_err(path, "buffer size does not match the image size"))?;
    write_png(path, &buf)
}

/// Encodes an image as PNG in memory and writes it atomically (temp file, fsync, rename).
fn write_png<P, C>(path: &Path, buf: &image::ImageBuffer<P, C>) -> Result<()>
where
    P: image::PixelWithColorType,
    [P::Subpixel]: image::EncodableLayout,
    C: std::ops::Deref<Target = [P::Subpixel]>,
{
    let mut bytes = std::io::Cursor::new(Vec::new());
    buf.write_to(&mut bytes, image::ImageFormat::Png)
        .map_err(|e| image_err(path, e))?;
    vo_geometry::io::write_atomic(path, bytes.get_ref()).map_err(|e| DataError::Write {
        path: e.path,
        source: e.source,
    })
}

/// Per output index, the (source index, weight) pairs of a 1-D resampling from `n_in` to `n_out`.
fn axis_weights(n_in: usize, n_out: usize) -> Vec<Vec<(usize, f32)>> {
    let scale = n_in as f64 / n_out as f64;
    (0..n_out)
        .map(|o| {
            if scale <= 1.0 {
                // Enlarging: bilinear with half-pixel centres, clamped at the border.
                let src = ((o as f64 + 0.5) * scale - 0.5).clamp(0.0, (n_in - 1) as f64);
                let i0 = src.floor() as usize;
                let a = src - i0 as f64;
                let i1 = (i0 + 1).min(n_in - 1);
                vec![(i0, (1.0 - a) as f32), (i1, a as f32)]
            } else {
                // Shrinking: average of the source pixels the output pixel covers (area filter), so
                // that no input pixel is skipped and high frequencies do not alias.
                let lo = o as f64 * scale;
                let hi = (lo + scale).min(n_in as f64);
                let mut w = Vec::new();
                let mut j = lo.floor() as usize;
                while (j as f64) < hi && j < n_in {
                    let overlap = (hi.min(j as f64 + 1.0) - lo.max(j as f64)).max(0.0);
                    if overlap > 0.0 {
                        w.push((j, (overlap / scale) as f32));
                    }
                    j += 1;
                }
                w
            }
        })
        .collect()
}

/// Resamples planar `channels`×`h`×`w` data to `out_h`×`out_w` (separable filter).
pub fn resize_planar(
    data: &[f32],
    channels: usize,
    h: usize,
    w: usize,
    out_h: usize,
    out_w: usize,
) -> Vec<f32> {
    let wx = axis_weights(w, out_w);
    let wy = axis_weights(h, out_h);
    let mut tmp = vec![0.0f32; channels * h * out_w];
    for c in 0..channels {
        for y in 0..h {
            let row = &data[(c * h + y) * w..(c * h + y + 1) * w];
            let out = &mut tmp[(c * h + y) * out_w..(c * h + y + 1) * out_w];
            for (o, ws) in out.iter_mut().zip(&wx) {
                *o = ws.iter().map(|&(j, k)| row[j] * k).sum();
            }
        }
    }
    let mut out = vec![0.0f32; channels * out_h * out_w];
    for c in 0..channels {
        for (oy, ws) in wy.iter().enumerate() {
            let dst = &mut out[(c * out_h + oy) * out_w..(c * out_h + oy + 1) * out_w];
            for &(j, k) in ws {
                let src = &tmp[(c * h + j) * out_w..(c * h + j + 1) * out_w];
                for (d, s) in dst.iter_mut().zip(src) {
                    *d += s * k;
                }
            }
        }
    }
    out
}

impl RgbImage {
    /// Value of channel `c` at (row y, column x).
    pub fn get(&self, c: usize, y: usize, x: usize) -> f32 {
        self.data[(c * self.height + y) * self.width + x]
    }

    /// Resized to `height`×`width` (area average when shrinking, bilinear when enlarging).
    pub fn resized(&self, height: usize, width: usize) -> RgbImage {
        if height == self.height && width == self.width {
            return self.clone();
        }
        RgbImage {
            width,
            height,
            data: resize_planar(&self.data, 3, self.height, self.width, height, width),
        }
    }

    /// The `height`×`width` window whose top-left corner is (row `oy`, column `ox`);
    /// `None` when it does not fit.
    pub fn cropped(&self, ox: usize, oy: usize, width: usize, height: usize) -> Option<RgbImage> {
        if ox + width > self.width || oy + height > self.height {
            return None;
        }
        let mut data = Vec::with_capacity(3 * width * height);
        for c in 0..3 {
            for y in oy..oy + height {
                let start = (c * self.height + y) * self.width + ox;
                data.extend_from_slice(&self.data[start..start + width]);
            }
        }
        Some(RgbImage {
            width,
            height,
            data,
        })
    }

    /// Mirrored left–right.
    pub fn flipped_horizontally(&self) -> RgbImage {
        let mut out = self.clone();
        for row in out.data.chunks_exact_mut(self.width) {
            row.reverse();
        }
        out
    }
}

/// Reads a 16-bit depth PNG: depth = value / 256, 0 = no value.
pub fn read_depth_png(path: &Path) -> Result<DepthMap> {
    let img = open_image(path)?;
    let grey = match img {
        image::DynamicImage::ImageLuma16(g) => g,
        other => {
            return Err(image_err(
                path,
                format!(
                    "expected a 16-bit grey depth PNG, found {:?}",
                    other.color()
                ),
            ))
        }
    };
    let (w, h) = (grey.width() as usize, grey.height() as usize);
    let data = grey.into_raw().iter().map(|&v| v as f32 / 256.0).collect();
    Ok(DepthMap {
        width: w,
        height: h,
        data,
    })
}

/// Writes a 16-bit depth PNG (value = round(depth·256), clamped to 65535; ≤ 0 or NaN → 0).
pub fn write_depth_png(path: &Path, depth: &DepthMap) -> Result<()> {
    let raw: Vec<u16> = depth
        .data
        .iter()
        .map(|&d| {
            if d.is_nan() || d <= 0.0 {
                0
            } else {
                (d as f64 * 256.0).round().min(65535.0) as u16
            }
        })
        .collect();
    let buf = image::ImageBuffer::<image::Luma<u16>, Vec<u16>>::from_raw(
        depth.width as u32,
        depth.height as u32,
        raw,
    )
    .ok_or_else(|| image_err(path, "buffer size does not match the depth map size"))?;
    write_png(path, &buf)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ramp(h: usize, w: usize) -> RgbImage {
        let mut data = vec![0.0; 3 * h * w];
        for c in 0..3 {
            for y in 0..h {
                for x in 0..w {
                    data[(c * h + y) * w + x] = (x + 10 * y + 100 * c) as f32 / 1000.0;
                }
            }
        }
        RgbImage {
            width: w,
            height: h,
            data,
        }
    }

    #[test]
    fn png_round_trip_is_planar_rgb() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("a.png");
        let mut buf = image::RgbImage::new(3, 2);
        buf.put_pixel(2, 1, image::Rgb([255, 0, 51]));
        buf.save(&p).unwrap();
        let img = load_rgb(&p).unwrap();
        assert_eq!((img.width, img.height, img.data.len()), (3, 2, 18));
        assert_eq!(img.get(0, 1, 2), 1.0);
        assert_eq!(img.get(1, 1, 2), 0.0);
        assert!((img.get(2, 1, 2) - 0.2).abs() < 1e-6);
        assert_eq!(img.get(0, 0, 0), 0.0);
        let q = dir.path().join("b.png");
        save_rgb(&q, &img).unwrap();
        assert_eq!(load_rgb(&q).unwrap(), img);
        assert_eq!(image_size(&q).unwrap(), (3, 2));
    }

    #[test]
    fn corrupt_and_missing_png_name_the_file() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("broken.png");
        std::fs::write(&p, b"\x89PNG\r\n\x1a\nthis is not a png").unwrap();
        let msg = load_rgb(&p).unwrap_err().to_string();
        assert!(
            msg.contains("broken.png") && msg.contains("cannot decode"),
            "{msg}"
        );
        let msg = read_depth_png(&p).unwrap_err().to_string();
        assert!(msg.contains("broken.png"), "{msg}");
        let msg = load_rgb(&dir.path().join("gone.png"))
            .unwrap_err()
            .to_string();
        assert!(
            msg.contains("gone.png") && msg.contains("cannot read"),
            "{msg}"
        );
    }

    #[test]
    fn jpeg_frames_decode_by_content_whatever_their_name() {
        let dir = tempfile::tempdir().unwrap();
        let buf = image::RgbImage::from_pixel(16, 8, image::Rgb([200, 100, 50]));
        let mut bytes = std::io::Cursor::new(Vec::new());
        image::codecs::jpeg::JpegEncoder::new_with_quality(&mut bytes, 100)
            .encode_image(&buf)
            .unwrap();
        for name in ["a.jpg", "b.JPEG", "misnamed.png"] {
            let p = dir.path().join(name);
            std::fs::write(&p, bytes.get_ref()).unwrap();
            assert!(is_frame_file(&p), "{name}");
            assert_eq!(image_size(&p).unwrap(), (16, 8), "{name}");
            let img = load_rgb(&p).unwrap();
            assert_eq!((img.width, img.height), (16, 8));
            // Quality-100 JPEG of a flat colour: within a few grey levels.
            for (c, want) in [200.0, 100.0, 50.0].into_iter().enumerate() {
                let v = img.get(c, 4, 8) * 255.0;
                assert!((v - want).abs() < 3.0, "{name} channel {c}: {v} vs {want}");
            }
        }
        assert!(!is_frame_file(&dir.path().join("notes.txt")));
        let p = dir.path().join("cut.jpg");
        std::fs::write(&p, &bytes.get_ref()[..40]).unwrap();
        let msg = load_rgb(&p).unwrap_err().to_string();
        assert!(
            msg.contains("cut.jpg") && msg.contains("cannot decode"),
            "{msg}"
        );
    }

    #[test]
    fn sixteen_bit_pngs_scale_to_unit_range() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("rgb16.png");
        let mut buf = image::ImageBuffer::<image::Rgb<u16>, Vec<u16>>::new(2, 1);
        buf.put_pixel(0, 0, image::Rgb([65535, 32768, 0]));
        buf.put_pixel(1, 0, image::Rgb([257, 13107, 65535]));
        buf.save(&p).unwrap();
        let img = load_rgb(&p).unwrap();
        let want = [[1.0, 32768.0 / 65535.0, 0.0], [1.0 / 255.0, 0.2, 1.0]];
        for (x, px) in want.iter().enumerate() {
            for (c, w) in px.iter().enumerate() {
                assert!((img.get(c, 0, x) - w).abs() < 1e-6, "x {x} c {c}");
            }
        }
        let q = dir.path().join("grey16.png");
        image::ImageBuffer::<image::Luma<u16>, Vec<u16>>::from_pixel(1, 1, image::Luma([16384]))
            .save(&q)
            .unwrap();
        let g = load_rgb(&q).unwrap();
        assert!(g.data.iter().all(|v| (v - 16384.0 / 65535.0).abs() < 1e-6));
    }

    #[test]
    fn numbered_frames_are_found_under_any_frame_extension() {
        let dir = tempfile::tempdir().unwrap();
        assert_eq!(frame_extension(dir.path(), "000000"), "png");
        std::fs::write(dir.path().join("000000.jpg"), b"x").unwrap();
        assert_eq!(frame_extension(dir.path(), "000000"), "jpg");
        let listed = dir.path().join("000000.png");
        assert_eq!(existing_frame_path(listed), dir.path().join("000000.jpg"));
        let gone = dir.path().join("000001.png");
        assert_eq!(existing_frame_path(gone.clone()), gone);
    }

    #[test]
    fn rgb24_bytes_become_planar_frames() {
        let img = RgbImage::from_rgb24(2, 1, &[255, 0, 51, 0, 255, 0]).unwrap();
        assert_eq!(img.get(0, 0, 0), 1.0);
        assert!((img.get(2, 0, 0) - 0.2).abs() < 1e-6);
        assert_eq!(img.get(1, 0, 1), 1.0);
        assert!(RgbImage::from_rgb24(2, 2, &[0; 6]).is_none());
        let frames = [img.clone()];
        let src: &[RgbImage] = &frames;
        assert_eq!(src.frame_count(), 1);
        assert_eq!(src.frame_size(0).unwrap(), (2, 1));
        assert_eq!(src.frame(0).unwrap(), img);
    }

    #[test]
    fn area_downscale_averages_blocks() {
        let img = ramp(4, 6);
        let small = img.resized(2, 3);
        for c in 0..3 {
            for y in 0..2 {
                for x in 0..3 {
                    let mean: f32 = (0..2)
                        .flat_map(|dy| (0..2).map(move |dx| (dy, dx)))
                        .map(|(dy, dx)| img.get(c, 2 * y + dy, 2 * x + dx))
                        .sum::<f32>()
                        / 4.0;
                    assert!((small.get(c, y, x) - mean).abs() < 1e-6);
                }
            }
        }
        // Non-integer factor keeps the mean of a ramp's rows and a constant stays constant.
        let k = RgbImage {
            width: 7,
            height: 5,
            data: vec![0.25; 105],
        };
        assert!(k.resized(3, 4).data.iter().all(|v| (v - 0.25).abs() < 1e-6));
    }

    #[test]
    fn bilinear_upscale_matches_half_pixel_formula() {
        let img = ramp(2, 3);
        let big = img.resized(4, 6);
        // Output column 1: src = 1.5·0.5 − 0.5 = 0.25; row 2: src = 2.5·0.5 − 0.5 = 0.75.
        let expect = img.get(1, 0, 0) * 0.75 * 0.25
            + img.get(1, 0, 1) * 0.25 * 0.25
            + img.get(1, 1, 0) * 0.75 * 0.75
            + img.get(1, 1, 1) * 0.25 * 0.75;
        assert!((big.get(1, 2, 1) - expect).abs() < 1e-6);
        // Border clamps.
        assert!((big.get(0, 0, 0) - img.get(0, 0, 0)).abs() < 1e-6);
        assert_eq!(img.resized(2, 3), img);
    }

    #[test]
    fn crop_and_flip() {
        let img = ramp(4, 5);
        let c = img.cropped(1, 2, 3, 2).unwrap();
        assert_eq!((c.width, c.height), (3, 2));
        assert_eq!(c.get(2, 1, 2), img.get(2, 3, 3));
        assert!(img.cropped(3, 0, 3, 1).is_none());
        let f = img.flipped_horizontally();
        assert_eq!(f.get(1, 2, 0), img.get(1, 2, 4));
        assert_eq!(f.flipped_horizontally(), img);
    }

    #[test]
    fn depth_png_round_trip() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("d.png");
        let mut d = DepthMap::zeros(2, 3);
        d.data = vec![0.0, 1.5, 80.0, 100.25, -1.0, 300.0];
        write_depth_png(&p, &d).unwrap();
        let r = read_depth_png(&p).unwrap();
        assert_eq!((r.width, r.height), (3, 2));
        assert_eq!(r.data, vec![0.0, 1.5, 80.0, 100.25, 0.0, 65535.0 / 256.0]);
        // An 8-bit PNG is not a depth map.
        let q = dir.path().join("rgb.png");
        image::RgbImage::new(2, 2).save(&q).unwrap();
        let msg = read_depth_png(&q).unwrap_err().to_string();
        assert!(msg.contains("rgb.png") && msg.contains("16-bit"), "{msg}");
    }
}
