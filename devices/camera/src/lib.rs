//! fastrlap-camera: what the car's camera delivers (MJPEG, YUYV or BGRx buffers at its own size)
//! turned into the bus contract's 128x128 RGB frame: decoded, cropped, area-averaged.
//! [`Replay`] plays recorded buffers as a camera, for a car without one and for tests.
//! Frames come from V4L2 devices ([`V4l2Camera`]) or, with the `gstreamer` feature, from
//! GStreamer pipelines ([`pipeline`]).

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

pub mod pipeline;
pub mod v4l2;

#[cfg(feature = "gstreamer")]
pub use pipeline::GstCamera;
pub use v4l2::V4l2Camera;

/// The side of the square RGB frame on the bus.
pub const SIZE: usize = 128;

/// How the camera encodes its buffers.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Format {
    /// Each buffer a JPEG.
    Mjpeg,
    /// YUV 4:2:2, Y0 U Y1 V per two pixels.
    Yuyv,
    /// Blue, green, red and a byte unused per pixel, rows possibly padded: what a
    /// GStreamer pipeline hands its appsink (`video/x-raw,format=BGRx`).
    Bgrx,
}

/// The part of the camera image that becomes the frame, in camera pixels.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Crop {
    pub x: usize,
    pub y: usize,
    pub width: usize,
    pub height: usize,
}

impl Crop {
    /// The largest centred square of a `width` x `height` image (no distortion).
    pub fn centered_square(width: usize, height: usize) -> Crop {
        let side = width.min(height);
        Crop {
            x: (width - side) / 2,
            y: (height - side) / 2,
            width: side,
            height: side,
        }
    }

    /// The whole image.
    pub fn whole(width: usize, height: usize) -> Crop {
        Crop {
            x: 0,
            y: 0,
            width,
            height,
        }
    }

    fn check(&self, width: usize, height: usize) -> Result<(), CameraError> {
        let fits = self.width > 0
            && self.height > 0
            && self.x + self.width <= width
            && self.y + self.height <= height;
        if fits {
            Ok(())
        } else {
            Err(CameraError::Crop {
                crop: *self,
                width,
                height,
            })
        }
    }
}

/// Why a buffer did not become a frame.
#[derive(Debug, thiserror::Error)]
pub enum CameraError {
    #[error("not a readable JPEG: {0}")]
    Jpeg(String),
    #[error("the JPEG is {got_w}x{got_h}, the camera is configured for {width}x{height}")]
    Size {
        got_w: usize,
        got_h: usize,
        width: usize,
        height: usize,
    },
    #[error("a YUYV buffer of {got} bytes, expected {expected} for {width}x{height}")]
    YuyvLength {
        got: usize,
        expected: usize,
        width: usize,
        height: usize,
    },
    #[error(
        "a BGRx buffer of {got} bytes is not {height} rows of at least {width} pixels of 4 bytes"
    )]
    BgrxLength {
        got: usize,
        width: usize,
        height: usize,
    },
    #[error("crop {crop:?} does not fit a {width}x{height} image")]
    Crop {
        crop: Crop,
        width: usize,
        height: usize,
    },
    #[error("YUYV needs an even width, got {0}")]
    OddWidth(usize),
    #[error("{path}: {error}")]
    Read {
        path: PathBuf,
        error: std::io::Error,
    },
    #[error("{path}: {message}")]
    Recording { path: PathBuf, message: String },
    #[error("camera {path}: {message}")]
    Device { path: PathBuf, message: String },
    /// A GStreamer pipeline failed: the element that said so, and what it said.
    #[error("GStreamer {element}: {message}")]
    Pipeline { element: String, message: String },
    /// A GStreamer pipeline delivered no frame within the deadline.
    #[error("GStreamer pipeline: no frame for {0:?}")]
    NoFrame(Duration),
    #[error(
        "this build has no GStreamer camera source: build with the `gstreamer` feature, where \
         GStreamer's development files are (on Debian: apt install libgstreamer1.0-dev \
         libgstreamer-plugins-base1.0-dev; JetPack has them)"
    )]
    NoGstreamer,
}

/// Decodes a JPEG to RGB: (pixels, width, height). With `expect`, a JPEG of another size is
/// refused from its header, before its pixels are allocated (a corrupt header may claim
/// up to 65535 x 65535).
pub fn decode_jpeg(
    jpeg: &[u8],
    expect: Option<(usize, usize)>,
) -> Result<(Vec<u8>, usize, usize), CameraError> {
    use zune_jpeg::JpegDecoder;
    use zune_jpeg::zune_core::colorspace::ColorSpace;
    use zune_jpeg::zune_core::options::DecoderOptions;
    let options = DecoderOptions::default().jpeg_set_out_colorspace(ColorSpace::RGB);
    let mut decoder = JpegDecoder::new_with_options(jpeg, options);
    // zune-jpeg 0.4 asserts on some corrupt images (found by fuzzing: worker.rs, an
    // upsampling buffer's length); a bad frame must not take the camera down with it.
    let contained = |e| CameraError::Jpeg(format!("the decoder gave up on a corrupt image: {e}"));
    decoder
        .decode_headers()
        .map_err(|e| CameraError::Jpeg(format!("{e:?}")))?;
    let (w, h) = decoder
        .dimensions()
        .ok_or_else(|| CameraError::Jpeg("no dimensions".into()))?;
    if let Some((width, height)) = expect
        && (w, h) != (width, height)
    {
        return Err(CameraError::Size {
            got_w: w,
            got_h: h,
            width,
            height,
        });
    }
    let pixels = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| decoder.decode()))
        .map_err(|panic| contained(panic_message(&panic)))?
        .map_err(|e| CameraError::Jpeg(format!("{e:?}")))?;
    if pixels.len() != w * h * 3 {
        return Err(CameraError::Jpeg(format!(
            "decoded to {} bytes for {w}x{h} RGB",
            pixels.len()
        )));
    }
    Ok((pixels, w, h))
}

fn panic_message(panic: &Box<dyn std::any::Any + Send>) -> String {
    match (panic.downcast_ref::<String>(), panic.downcast_ref::<&str>()) {
        (Some(s), _) => s.clone(),
        (_, Some(s)) => s.to_string(),
        _ => "a panic".into(),
    }
}

/// Area-averages `crop` of a `width`-wide RGB image into the SIZE x SIZE frame `out`
/// (each frame pixel the mean of the camera pixels it covers; nearest when enlarging).
pub fn scale(rgb: &[u8], width: usize, crop: Crop, out: &mut [u8]) {
    scale_pixels(rgb, Layout::RGB, width * 3, crop, out);
}

/// Where red, green and blue are in a pixel of `bytes` bytes.
#[derive(Debug, Clone, Copy)]
struct Layout {
    bytes: usize,
    rgb: [usize; 3],
}

impl Layout {
    const RGB: Layout = Layout {
        bytes: 3,
        rgb: [0, 1, 2],
    };
    const BGRX: Layout = Layout {
        bytes: 4,
        rgb: [2, 1, 0],
    };
}

/// [`scale`] for any pixel layout and row stride (bytes from one row to the next), so a
/// mapped buffer is read where it lies.
fn scale_pixels(pixels: &[u8], layout: Layout, stride: usize, crop: Crop, out: &mut [u8]) {
    assert_eq!(out.len(), SIZE * SIZE * 3, "a frame is {SIZE}x{SIZE} RGB");
    let span = |i: usize, len: usize| {
        let a = i * len / SIZE;
        (a, ((i + 1) * len / SIZE).max(a + 1).min(len))
    };
    let b = layout.bytes;
    for y in 0..SIZE {
        let (y0, y1) = span(y, crop.height);
        for x in 0..SIZE {
            let (x0, x1) = span(x, crop.width);
            let mut sum = [0u32; 3];
            for sy in crop.y + y0..crop.y + y1 {
                let row = &pixels[sy * stride + (crop.x + x0) * b..sy * stride + (crop.x + x1) * b];
                for px in row.chunks_exact(b) {
                    for (k, &at) in layout.rgb.iter().enumerate() {
                        sum[k] += u32::from(px[at]);
                    }
                }
            }
            let n = ((y1 - y0) * (x1 - x0)) as u32;
            for k in 0..3 {
                out[(y * SIZE + x) * 3 + k] = ((sum[k] + n / 2) / n) as u8;
            }
        }
    }
}

/// YUYV (BT.601, limited range) to RGB, for the rows of `crop` only.
fn yuyv_rows_to_rgb(yuyv: &[u8], width: usize, crop: Crop, rgb: &mut [u8]) {
    let clamp = |v: i32| v.clamp(0, 255) as u8;
    for y in crop.y..crop.y + crop.height {
        let row = &yuyv[y * width * 2..(y + 1) * width * 2];
        for (pair, quad) in row.chunks_exact(4).enumerate() {
            let (u, v) = (i32::from(quad[1]) - 128, i32::from(quad[3]) - 128);
            for (k, luma) in [quad[0], quad[2]].into_iter().enumerate() {
                let c = (i32::from(luma) - 16) * 298;
                let at = (y * width + pair * 2 + k) * 3;
                rgb[at] = clamp((c + 409 * v + 128) >> 8);
                rgb[at + 1] = clamp((c - 100 * u - 208 * v + 128) >> 8);
                rgb[at + 2] = clamp((c + 516 * u + 128) >> 8);
            }
        }
    }
}

/// Turns camera buffers into frames; keeps its scratch memory between frames.
#[derive(Debug)]
pub struct Converter {
    pub format: Format,
    pub width: usize,
    pub height: usize,
    pub crop: Crop,
    rgb: Vec<u8>,
}

impl Converter {
    pub fn new(
        format: Format,
        width: usize,
        height: usize,
        crop: Crop,
    ) -> Result<Converter, CameraError> {
        crop.check(width, height)?;
        if format == Format::Yuyv && !width.is_multiple_of(2) {
            return Err(CameraError::OddWidth(width));
        }
        Ok(Converter {
            format,
            width,
            height,
            crop,
            rgb: Vec::new(),
        })
    }

    /// Writes the 128x128 RGB frame of `buffer` into `out`.
    pub fn frame(&mut self, buffer: &[u8], out: &mut [u8]) -> Result<(), CameraError> {
        match self.format {
            Format::Mjpeg => {
                let (rgb, _, _) = decode_jpeg(buffer, Some((self.width, self.height)))?;
                self.rgb = rgb;
            }
            Format::Yuyv => {
                let expected = self.width * self.height * 2;
                if buffer.len() != expected {
                    return Err(CameraError::YuyvLength {
                        got: buffer.len(),
                        expected,
                        width: self.width,
                        height: self.height,
                    });
                }
                self.rgb.resize(self.width * self.height * 3, 0);
                yuyv_rows_to_rgb(buffer, self.width, self.crop, &mut self.rgb);
            }
            Format::Bgrx => {
                // Rows may be padded: the stride is what the buffer holds per row.
                let stride = buffer.len() / self.height;
                if stride < self.width * 4 || stride * self.height != buffer.len() {
                    return Err(CameraError::BgrxLength {
                        got: buffer.len(),
                        width: self.width,
                        height: self.height,
                    });
                }
                scale_pixels(buffer, Layout::BGRX, stride, self.crop, out);
                return Ok(());
            }
        }
        scale(&self.rgb, self.width, self.crop, out);
        Ok(())
    }
}

/// Splits a recording of MJPEG buffers (JPEGs back to back) into its JPEGs.
fn split_jpegs(bytes: &[u8]) -> Vec<&[u8]> {
    let mut out = Vec::new();
    let mut start = None;
    let mut i = 0;
    while i + 1 < bytes.len() {
        match (bytes[i], bytes[i + 1]) {
            (0xFF, 0xD8) if start.is_none() => {
                start = Some(i);
                i += 2;
            }
            (0xFF, 0xD9) if start.is_some() => {
                out.push(&bytes[start.take().unwrap_or(0)..i + 2]);
                i += 2;
            }
            _ => i += 1,
        }
    }
    out
}

/// Recorded camera buffers played as a camera at `fps`, looping: MJPEG recordings are
/// JPEGs back to back, YUYV recordings raw buffers back to back.
pub struct Replay {
    buffers: Vec<Vec<u8>>,
    fps: f64,
    started: Instant,
}

impl Replay {
    pub fn open(
        path: &Path,
        format: Format,
        width: usize,
        height: usize,
        fps: f64,
    ) -> Result<Replay, CameraError> {
        let bytes = std::fs::read(path).map_err(|error| CameraError::Read {
            path: path.to_path_buf(),
            error,
        })?;
        let bad = |message: String| CameraError::Recording {
            path: path.to_path_buf(),
            message,
        };
        let buffers: Vec<Vec<u8>> = match format {
            Format::Mjpeg => split_jpegs(&bytes)
                .into_iter()
                .map(<[u8]>::to_vec)
                .collect(),
            Format::Yuyv | Format::Bgrx => {
                let size = width * height * if format == Format::Yuyv { 2 } else { 4 };
                if size == 0 || !bytes.len().is_multiple_of(size) {
                    return Err(bad(format!(
                        "{} bytes is not a whole number of {width}x{height} {format:?} buffers ({size} bytes each)",
                        bytes.len()
                    )));
                }
                bytes.chunks_exact(size).map(<[u8]>::to_vec).collect()
            }
        };
        if buffers.is_empty() {
            return Err(bad(format!("no {format:?} buffers in it")));
        }
        if !(fps.is_finite() && fps > 0.0) {
            return Err(bad(format!("fps must be > 0, got {fps}")));
        }
        Ok(Replay {
            buffers,
            fps,
            started: Instant::now(),
        })
    }

    pub fn len(&self) -> usize {
        self.buffers.len()
    }

    pub fn is_empty(&self) -> bool {
        self.buffers.is_empty()
    }

    /// The buffer the camera delivered most recently, and when (its capture instant).
    pub fn newest(&self) -> (&[u8], Instant) {
        let n = (self.started.elapsed().as_secs_f64() * self.fps).floor();
        let at = self.started + Duration::from_secs_f64(n / self.fps);
        (&self.buffers[n as usize % self.buffers.len()], at)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A test picture: a horizontal red ramp, a vertical green ramp, blue 40.
    fn picture(w: usize, h: usize) -> Vec<u8> {
        let mut rgb = vec![0u8; w * h * 3];
        for y in 0..h {
            for x in 0..w {
                let at = (y * w + x) * 3;
                rgb[at] = (x * 255 / (w - 1)) as u8;
                rgb[at + 1] = (y * 255 / (h - 1)) as u8;
                rgb[at + 2] = 40;
            }
        }
        rgb
    }

    fn jpeg(rgb: &[u8], w: usize, h: usize) -> Vec<u8> {
        let mut out = Vec::new();
        jpeg_encoder::Encoder::new(&mut out, 95)
            .encode(rgb, w as u16, h as u16, jpeg_encoder::ColorType::Rgb)
            .unwrap();
        out
    }

    /// RGB to YUYV (BT.601 limited range), the camera's side.
    fn yuyv(rgb: &[u8], w: usize, h: usize) -> Vec<u8> {
        let yuv = |p: &[u8]| {
            let (r, g, b) = (f64::from(p[0]), f64::from(p[1]), f64::from(p[2]));
            (
                16.0 + 0.257 * r + 0.504 * g + 0.098 * b,
                128.0 - 0.148 * r - 0.291 * g + 0.439 * b,
                128.0 + 0.439 * r - 0.368 * g - 0.071 * b,
            )
        };
        let mut out = Vec::with_capacity(w * h * 2);
        for px in rgb.chunks_exact(6) {
            let (y0, u0, v0) = yuv(&px[..3]);
            let (y1, u1, v1) = yuv(&px[3..]);
            out.extend_from_slice(&[
                y0.round() as u8,
                ((u0 + u1) / 2.0).round() as u8,
                y1.round() as u8,
                ((v0 + v1) / 2.0).round() as u8,
            ]);
        }
        out
    }

    /// RGB to BGRx rows, each followed by `pad` bytes.
    fn bgrx(rgb: &[u8], w: usize, pad: usize) -> Vec<u8> {
        rgb.chunks_exact(w * 3)
            .flat_map(|row| {
                row.chunks_exact(3)
                    .flat_map(|p| [p[2], p[1], p[0], 0xAA])
                    .chain(std::iter::repeat_n(0x55, pad))
                    .collect::<Vec<u8>>()
            })
            .collect()
    }

    fn mean_abs_diff(a: &[u8], b: &[u8]) -> f64 {
        a.iter()
            .zip(b)
            .map(|(x, y)| f64::from(x.abs_diff(*y)))
            .sum::<f64>()
            / a.len() as f64
    }

    #[test]
    fn a_square_image_scales_to_the_frame_by_area() {
        let src = picture(256, 256);
        let mut out = vec![0u8; SIZE * SIZE * 3];
        scale(&src, 256, Crop::whole(256, 256), &mut out);
        // Each frame pixel is the mean of a 2x2 block.
        let at = |x: usize, y: usize, k: usize| f64::from(src[(y * 256 + x) * 3 + k]);
        let want = (at(20, 10, 0) + at(21, 10, 0) + at(20, 11, 0) + at(21, 11, 0)) / 4.0;
        assert!((f64::from(out[(5 * SIZE + 10) * 3]) - want).abs() <= 0.5);
        assert_eq!(out[2], 40);
    }

    #[test]
    fn mjpeg_and_yuyv_give_the_same_frame_as_the_picture() {
        let (w, h) = (320, 240);
        let src = picture(w, h);
        let crop = Crop::centered_square(w, h);
        assert_eq!(
            crop,
            Crop {
                x: 40,
                y: 0,
                width: 240,
                height: 240
            }
        );
        let mut want = vec![0u8; SIZE * SIZE * 3];
        scale(&src, w, crop, &mut want);
        for (format, buffer) in [
            (Format::Mjpeg, jpeg(&src, w, h)),
            (Format::Yuyv, yuyv(&src, w, h)),
            (Format::Bgrx, bgrx(&src, w, 0)),
            // Rows padded to a stride beyond the width, as a pipeline may hand them over.
            (Format::Bgrx, bgrx(&src, w, 64)),
        ] {
            let mut c = Converter::new(format, w, h, crop).unwrap();
            let mut got = vec![0u8; SIZE * SIZE * 3];
            c.frame(&buffer, &mut got).unwrap();
            let err = mean_abs_diff(&got, &want);
            assert!(err < 3.0, "{format:?}: mean error {err}");
        }
    }

    #[test]
    fn wrong_buffers_are_errors_not_panics() {
        let mut c =
            Converter::new(Format::Yuyv, 320, 240, Crop::centered_square(320, 240)).unwrap();
        let mut out = vec![0u8; SIZE * SIZE * 3];
        assert!(matches!(
            c.frame(&[0u8; 100], &mut out),
            Err(CameraError::YuyvLength { .. })
        ));
        let mut m = Converter::new(Format::Mjpeg, 320, 240, Crop::whole(320, 240)).unwrap();
        assert!(matches!(
            m.frame(b"not a jpeg", &mut out),
            Err(CameraError::Jpeg(_))
        ));
        let small = jpeg(&picture(64, 48), 64, 48);
        assert!(matches!(
            m.frame(&small, &mut out),
            Err(CameraError::Size { .. })
        ));
        let mut truncated = jpeg(&picture(320, 240), 320, 240);
        truncated.truncate(truncated.len() / 3);
        let _ = m.frame(&truncated, &mut out);
        let mut b = Converter::new(Format::Bgrx, 320, 240, Crop::whole(320, 240)).unwrap();
        for wrong in [0, 320 * 4 * 240 - 4, 319 * 4 * 240] {
            assert!(matches!(
                b.frame(&vec![0u8; wrong], &mut out),
                Err(CameraError::BgrxLength { .. })
            ));
        }
        assert!(
            Converter::new(
                Format::Mjpeg,
                320,
                240,
                Crop {
                    x: 200,
                    y: 0,
                    width: 200,
                    height: 10
                }
            )
            .is_err()
        );
    }

    /// A 64x48 JPEG on which zune-jpeg's decoder panics (found by the camera fuzz target;
    /// its first three bytes are the target's format and size) is refused with an error.
    #[test]
    fn a_jpeg_the_decoder_panics_on_is_refused() {
        let input = include_bytes!("../../../fuzz/regressions/camera/zune-upsampling-assertion");
        let crop = Crop::centered_square(64, 48);
        let mut m = Converter::new(Format::Mjpeg, 64, 48, crop).unwrap();
        let mut out = vec![0; SIZE * SIZE * 3];
        let e = m.frame(&input[3..], &mut out).unwrap_err();
        assert!(e.to_string().contains("gave up on a corrupt image"), "{e}");
    }

    #[test]
    fn a_replay_splits_mjpeg_recordings_and_plays_the_newest() {
        let dir = std::env::temp_dir().join(format!("fastrlap-camera-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("frames.mjpeg");
        let mut bytes = Vec::new();
        for k in 0..3 {
            let mut p = picture(64, 48);
            p[2] = k as u8;
            bytes.extend(jpeg(&p, 64, 48));
        }
        std::fs::write(&path, &bytes).unwrap();
        let replay = Replay::open(&path, Format::Mjpeg, 64, 48, 30.0).unwrap();
        assert_eq!(replay.len(), 3);
        let (buffer, at) = replay.newest();
        assert!(decode_jpeg(buffer, Some((64, 48))).is_ok());
        assert!(matches!(
            decode_jpeg(buffer, Some((640, 480))),
            Err(CameraError::Size { got_w: 64, .. })
        ));
        assert!(at <= Instant::now());
        std::fs::write(&path, [1u8, 2, 3]).unwrap();
        let e = Replay::open(&path, Format::Yuyv, 64, 48, 30.0)
            .err()
            .unwrap();
        assert!(e.to_string().contains("frames.mjpeg"), "{e}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
