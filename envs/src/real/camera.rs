//! Cameras of the real xArm adapter: the trait, a V4L2 backend, and the square crop/resize to the agent's image size.

use std::borrow::Cow;
use std::sync::Arc;
use std::time::Duration;

use fowm_proto::Error;
use image::imageops::{self, FilterType};
use image::{ImageBuffer, Rgb};
use v4l::buffer::{Flags, Type};
use v4l::device::{Device, Handle};
use v4l::io::mmap::Stream;
use v4l::io::traits::{CaptureStream, Stream as _};
use v4l::video::Capture;
use v4l::{Format, FourCC};

/// The largest image side `square_chw` produces.
pub const MAX_IMAGE_SIZE: usize = 1024;

/// How many mmap buffers the V4L2 stream cycles through.
const BUFFERS: u32 = 4;
/// How long `open` waits for the first frame (auto exposure can take a while to settle).
const FIRST_FRAME_TIMEOUT: Duration = Duration::from_secs(5);
/// How long `frame` waits for the next frame before giving up.
const FRAME_TIMEOUT: Duration = Duration::from_secs(2);
/// `POLLIN` from poll(2) (the same on every Linux architecture).
const POLLIN: i16 = 0x0001;
/// `ENODEV` (the device was unplugged), which v4l's stream drop tolerates.
const ENODEV: i32 = 19;

/// An interleaved RGB image (HWC), row-major, top row first.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct RgbFrame {
    pub width: usize,
    pub height: usize,
    pub pixels: Vec<u8>,
}

impl RgbFrame {
    /// A frame of `width`×`height` pixels; `pixels` must hold exactly 3 bytes a pixel.
    pub fn new(width: usize, height: usize, pixels: Vec<u8>) -> Result<Self, Error> {
        check_len("RGB", width, height, 3, pixels.len())?;
        Ok(Self { width, height, pixels })
    }
}

/// Checks that a `kind` frame of `width`×`height` at `bpp` bytes a pixel holds `len` bytes.
fn check_len(kind: &str, width: usize, height: usize, bpp: usize, len: usize) -> Result<(), Error> {
    if width == 0 || height == 0 {
        return Err(Error::bad_request(format!("{kind} frame {width}x{height} has no pixels")));
    }
    let expected = width.checked_mul(height).and_then(|n| n.checked_mul(bpp));
    if expected != Some(len) {
        let expected = expected.map_or_else(|| "too many".to_string(), |n| n.to_string());
        return Err(Error::bad_request(format!(
            "{kind} frame {width}x{height} needs {expected} bytes, got {len}"
        )));
    }
    Ok(())
}

/// A source of RGB frames.
pub trait Camera: Send {
    /// The latest frame, at the camera's native resolution.
    fn frame(&mut self) -> Result<RgbFrame, Error>;
    /// The camera in words, for logs (device, resolution, format).
    fn describe(&self) -> String;
}

/// Centre-crops `frame` to a square (its shorter side), resizes it to `size`×`size` with a
/// bilinear filter and returns the channel planes (3×size×size: all R, then all G, then all B).
/// A crop that is already `size`×`size` is copied exactly, without resampling.
pub fn square_chw(frame: &RgbFrame, size: usize) -> Result<Vec<u8>, Error> {
    if !(1..=MAX_IMAGE_SIZE).contains(&size) {
        return Err(Error::bad_request(format!(
            "image size {size} is outside 1..={MAX_IMAGE_SIZE}"
        )));
    }
    check_len("RGB", frame.width, frame.height, 3, frame.pixels.len())?;
    let side = frame.width.min(frame.height);
    let (x0, y0) = ((frame.width - side) / 2, (frame.height - side) / 2);
    let mut square = Vec::with_capacity(side * side * 3);
    for row in frame.pixels.chunks_exact(frame.width * 3).skip(y0).take(side) {
        square.extend_from_slice(&row[x0 * 3..(x0 + side) * 3]);
    }
    if side != size {
        let side32 = u32::try_from(side)
            .map_err(|_| Error::bad_request(format!("frame side {side} is too large")))?;
        let img = ImageBuffer::<Rgb<u8>, Vec<u8>>::from_raw(side32, side32, square)
            .ok_or_else(|| Error::internal("square crop has the wrong length"))?;
        // size <= MAX_IMAGE_SIZE, so it fits u32.
        square = imageops::resize(&img, size as u32, size as u32, FilterType::Triangle).into_raw();
    }
    let plane = size * size;
    let mut chw = vec![0u8; 3 * plane];
    for (i, px) in square.chunks_exact(3).enumerate() {
        chw[i] = px[0];
        chw[plane + i] = px[1];
        chw[2 * plane + i] = px[2];
    }
    Ok(chw)
}

/// Converts packed YUYV 4:2:2 (`width` even, 2 bytes a pixel) to interleaved RGB with the
/// BT.601 limited-range integer formulas.
pub fn yuyv_to_rgb(yuyv: &[u8], width: usize, height: usize) -> Result<Vec<u8>, Error> {
    check_len("YUYV", width, height, 2, yuyv.len())?;
    if !width.is_multiple_of(2) {
        return Err(Error::bad_request(format!(
            "YUYV frame {width}x{height}: the width must be even"
        )));
    }
    let mut rgb = Vec::with_capacity(width * height * 3);
    for q in yuyv.chunks_exact(4) {
        let (d, e) = (i32::from(q[1]) - 128, i32::from(q[3]) - 128);
        for y in [q[0], q[2]] {
            let c = 298 * (i32::from(y) - 16) + 128;
            let clip = |v: i32| (v >> 8).clamp(0, 255) as u8;
            rgb.extend_from_slice(&[
                clip(c + 409 * e),
                clip(c - 100 * d - 208 * e),
                clip(c + 516 * d),
            ]);
        }
    }
    Ok(rgb)
}

/// The negotiated capture layout.
#[derive(Clone, Copy, Debug)]
struct Layout {
    width: usize,
    height: usize,
    /// Bytes per row in the driver's buffers (rows may be padded).
    stride: usize,
    /// `true` for YUYV, `false` for RGB3.
    yuyv: bool,
}

impl Layout {
    /// Converts one driver buffer (`used` valid bytes) to an RGB frame.
    fn convert(&self, buf: &[u8], used: usize) -> Result<RgbFrame, String> {
        let row = self.width * if self.yuyv { 2 } else { 3 };
        let needed = self.stride * (self.height - 1) + row;
        let used = used.min(buf.len());
        if used < needed {
            return Err(format!("short frame: {used} of {needed} bytes"));
        }
        let packed: Cow<'_, [u8]> = if self.stride == row {
            Cow::Borrowed(&buf[..row * self.height])
        } else {
            Cow::Owned(buf[..needed].chunks(self.stride).flat_map(|r| &r[..row]).copied().collect())
        };
        let pixels = if self.yuyv {
            yuyv_to_rgb(&packed, self.width, self.height)
        } else {
            Ok(packed.into_owned())
        };
        pixels.and_then(|p| RgbFrame::new(self.width, self.height, p)).map_err(|e| e.message)
    }
}

/// A V4L2 capture device (e.g. the D435 colour stream) read through 4 mmap buffers.
pub struct V4l2Camera {
    path: String,
    card: String,
    layout: Layout,
    fourcc: FourCC,
    handle: Arc<Handle>,
    /// `None` only while dropping.
    stream: Option<Stream<'static>>,
}

impl V4l2Camera {
    /// Opens `path`, asks for YUYV at `width`×`height` (keeping the size the driver negotiates,
    /// falling back to RGB3), and starts streaming; fails unless a first frame arrives.
    pub fn open(path: &str, width: u32, height: u32) -> Result<Self, Error> {
        let fail =
            |what: &str, e: std::io::Error| Error::internal(format!("camera {path}: {what}: {e}"));
        let dev = Device::with_path(path).map_err(|e| fail("cannot open", e))?;
        let card =
            dev.query_caps().map(|c| c.card).map_err(|e| fail("cannot query capabilities", e))?;
        let (yuyv, rgb3) = (FourCC::new(b"YUYV"), FourCC::new(b"RGB3"));
        let mut format = dev
            .set_format(&Format::new(width, height, yuyv))
            .map_err(|e| fail("cannot set format YUYV", e))?;
        if format.fourcc != yuyv && format.fourcc != rgb3 {
            let offered = format.fourcc;
            format = dev
                .set_format(&Format::new(width, height, rgb3))
                .map_err(|e| fail("cannot set format RGB3", e))?;
            if format.fourcc != rgb3 {
                return Err(Error::internal(format!(
                    "camera {path} offers format {offered}, not YUYV or RGB3"
                )));
            }
        }
        let is_yuyv = format.fourcc == yuyv;
        let (w, h) = (format.width as usize, format.height as usize);
        let row = w * if is_yuyv { 2 } else { 3 };
        let stride = (format.stride as usize).max(row);
        if w == 0 || h == 0 || (is_yuyv && !w.is_multiple_of(2)) {
            return Err(Error::internal(format!(
                "camera {path} negotiated an unusable size {w}x{h} {}",
                format.fourcc
            )));
        }
        let mut stream = Stream::with_buffers(&dev, Type::VideoCapture, BUFFERS)
            .map_err(|e| fail("cannot map capture buffers", e))?;
        let layout = Layout { width: w, height: h, stride, yuyv: is_yuyv };
        stream.set_timeout(FIRST_FRAME_TIMEOUT);
        stream.next().map_err(|e| fail("cannot start streaming", e))?;
        stream.set_timeout(FRAME_TIMEOUT);
        let handle = dev.handle();
        let fourcc = format.fourcc;
        Ok(Self { path: path.to_string(), card, layout, fourcc, handle, stream: Some(stream) })
    }
}

impl Camera for V4l2Camera {
    /// Dequeues the next buffer, skipping ahead to the newest one already filled (so a slow
    /// caller gets a fresh frame, not the oldest queued) and over corrupted ones.
    fn frame(&mut self) -> Result<RgbFrame, Error> {
        let path = &self.path;
        let stream = self
            .stream
            .as_mut()
            .ok_or_else(|| Error::internal(format!("camera {path}: the stream is closed")))?;
        let mut problem = String::new();
        for _ in 0..=BUFFERS {
            let (buf, meta) = stream
                .next()
                .map_err(|e| Error::internal(format!("camera {path}: cannot read a frame: {e}")))?;
            let newer = self.handle.poll(POLLIN, 0).is_ok_and(|n| n > 0);
            if newer {
                continue;
            }
            if meta.flags.contains(Flags::ERROR) {
                problem = "the driver flagged the frame as corrupted".to_string();
                continue;
            }
            let used = if meta.bytesused == 0 { buf.len() } else { meta.bytesused as usize };
            match self.layout.convert(buf, used) {
                Ok(frame) => return Ok(frame),
                Err(e) => problem = e,
            }
        }
        if problem.is_empty() {
            problem = "frames keep arriving faster than they can be drained".to_string();
        }
        Err(Error::internal(format!("camera {path}: no usable frame: {problem}")))
    }

    fn describe(&self) -> String {
        let Layout { width, height, .. } = self.layout;
        format!("V4L2 camera {} ({}) {width}x{height} {}", self.path, self.card, self.fourcc)
    }
}

impl Drop for V4l2Camera {
    /// Stops the stream. If stopping fails for a reason other than an unplugged device
    /// (ENODEV), v4l's own drop would panic, so the buffers are leaked instead.
    fn drop(&mut self) {
        if let Some(mut stream) = self.stream.take() {
            match stream.stop() {
                Err(e) if e.raw_os_error() != Some(ENODEV) => std::mem::forget(stream),
                _ => drop(stream),
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(got: &[u8], want: [u8; 3]) -> bool {
        got.iter().zip(want).all(|(&g, w)| (i32::from(g) - i32::from(w)).abs() <= 2)
    }

    #[test]
    fn yuyv_white_black_and_red_convert_to_their_rgb_values() {
        let yuyv = [235, 128, 16, 128, 81, 90, 81, 240];
        let rgb = yuyv_to_rgb(&yuyv, 2, 2).unwrap();
        assert_eq!(&rgb[0..3], &[255, 255, 255]);
        assert_eq!(&rgb[3..6], &[0, 0, 0]);
        assert!(close(&rgb[6..9], [255, 0, 0]), "{:?}", &rgb[6..9]);
        assert!(close(&rgb[9..12], [255, 0, 0]), "{:?}", &rgb[9..12]);
    }

    #[test]
    fn yuyv_of_the_wrong_length_or_odd_width_is_an_error() {
        let e = yuyv_to_rgb(&[0; 6], 2, 2).unwrap_err();
        assert!(e.message.contains("needs 8 bytes, got 6"), "{}", e.message);
        assert!(yuyv_to_rgb(&[0; 6], 3, 1).unwrap_err().message.contains("even"));
        assert!(yuyv_to_rgb(&[], 0, 0).is_err());
    }

    #[test]
    fn rgb_frame_checks_its_length() {
        assert!(RgbFrame::new(2, 2, vec![0; 12]).is_ok());
        assert!(RgbFrame::new(2, 2, vec![0; 11]).unwrap_err().message.contains("needs 12"));
        assert!(RgbFrame::new(0, 2, vec![]).is_err());
    }

    /// A `width`×`height` frame: blue in the outer `border` columns, the rest `inner(x, y)`.
    fn framed(width: usize, height: usize, border: usize, inner: [u8; 3]) -> RgbFrame {
        let mut pixels = Vec::new();
        for _ in 0..height {
            for x in 0..width {
                let edge = x < border || x >= width - border;
                pixels.extend_from_slice(if edge { &[0, 0, 255] } else { &inner });
            }
        }
        RgbFrame::new(width, height, pixels).unwrap()
    }

    #[test]
    fn square_chw_centre_crops_away_the_side_columns() {
        let chw = square_chw(&framed(4, 2, 1, [200, 100, 50]), 2).unwrap();
        assert_eq!(chw, [vec![200; 4], vec![100; 4], vec![50; 4]].concat());
        let chw = square_chw(&framed(8, 4, 2, [200, 100, 50]), 2).unwrap();
        assert_eq!(chw, [vec![200; 4], vec![100; 4], vec![50; 4]].concat());
    }

    #[test]
    fn square_chw_puts_the_red_then_green_then_blue_planes() {
        let frame = RgbFrame::new(1, 1, vec![1, 2, 3]).unwrap();
        assert_eq!(square_chw(&frame, 1).unwrap(), [1, 2, 3]);
        assert_eq!(square_chw(&frame, 2).unwrap(), [1, 1, 1, 1, 2, 2, 2, 2, 3, 3, 3, 3]);
    }

    #[test]
    fn square_chw_copies_a_square_frame_of_the_target_size_exactly() {
        let pixels: Vec<u8> = (0..27).collect();
        let chw = square_chw(&RgbFrame::new(3, 3, pixels.clone()).unwrap(), 3).unwrap();
        let want: Vec<u8> =
            (0..3).flat_map(|c| pixels.iter().skip(c).step_by(3).copied()).collect();
        assert_eq!(chw, want);
    }

    #[test]
    fn square_chw_rejects_sizes_outside_the_bounds() {
        let frame = framed(4, 2, 1, [0; 3]);
        assert!(square_chw(&frame, 0).unwrap_err().message.contains("image size 0"));
        assert!(square_chw(&frame, 1025).unwrap_err().message.contains("image size 1025"));
        assert_eq!(square_chw(&frame, 1024).unwrap().len(), 3 * 1024 * 1024);
    }

    #[test]
    fn layout_drops_row_padding_and_rejects_short_buffers() {
        let layout = Layout { width: 2, height: 2, stride: 8, yuyv: false };
        let buf = [1, 2, 3, 4, 5, 6, 0, 0, 7, 8, 9, 10, 11, 12];
        let frame = layout.convert(&buf[..], buf.len()).unwrap();
        assert_eq!(frame.pixels, (1..=12).collect::<Vec<u8>>());
        let layout = Layout { width: 2, height: 2, stride: 10, yuyv: false };
        assert!(layout.convert(&buf[..], buf.len()).unwrap_err().contains("short frame"));
    }

    #[test]
    fn opening_a_missing_device_names_the_path() {
        let e = V4l2Camera::open("/dev/video-fowm-missing", 640, 480).err().unwrap();
        assert!(e.message.contains("camera /dev/video-fowm-missing: cannot open"), "{}", e.message);
    }
}
