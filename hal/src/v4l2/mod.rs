//! The V4L2 camera: a `/dev/video*` node streaming through a small ring of
//! mmap buffers, every frame converted to RGB8.
//!
//! [`convert`] holds the pure pixel conversions; `device` the ioctls; this
//! module the negotiation and the [`Camera`] state machine around them.

pub mod convert;
mod device;

use std::io;
use std::time::{Duration, Instant, SystemTime};

use crate::camera::{Camera, Frame, FrameFormat, PixelFormat};
use crate::error::{Error, ErrorKind, Result, io_error_kind};
use crate::time::Timestamp;
use device::{BufferRing, Dequeued, Device};

/// Capture settings for a V4L2 camera.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct V4l2Settings {
    /// Requested frame width, pixels; the driver may pick the nearest it has.
    pub width: u32,
    /// Requested frame height, pixels.
    pub height: u32,
    /// Requested frames per second.
    pub fps: f64,
    /// Preferred wire format; `None` picks the best the camera offers
    /// (uncompressed first: YUYV, then RGB3, then MJPG). A format the camera
    /// lacks falls back to that order with a warning.
    pub pixel_format: Option<PixelFormat>,
    /// mmap buffers in the ring shared with the driver.
    pub buffers: u32,
    /// Longest wait for a frame before `next_frame` fails with `Timeout`.
    pub timeout_ms: u64,
}

impl Default for V4l2Settings {
    fn default() -> Self {
        V4l2Settings {
            width: 640,
            height: 480,
            fps: 30.0,
            pixel_format: None,
            buffers: 4,
            timeout_ms: 2000,
        }
    }
}

/// Accepted ranges, shared by validation and its messages.
const MAX_FPS: f64 = 1000.0;
const BUFFERS: std::ops::RangeInclusive<u32> = 2..=32;
const TIMEOUT_MS: std::ops::RangeInclusive<u64> = 1..=60_000;

impl V4l2Settings {
    /// Checks every field; the message names the field and the allowed range.
    pub fn validate(&self) -> Result<(), String> {
        let side = 1..=convert::MAX_SIDE;
        if !side.contains(&self.width) {
            return Err(format!(
                "width: must be 1..={} pixels, got {}",
                convert::MAX_SIDE,
                self.width
            ));
        }
        if !side.contains(&self.height) {
            return Err(format!(
                "height: must be 1..={} pixels, got {}",
                convert::MAX_SIDE,
                self.height
            ));
        }
        if !(self.fps.is_finite() && self.fps > 0.0 && self.fps <= MAX_FPS) {
            return Err(format!(
                "fps: must be above 0 and at most {MAX_FPS}, got {}",
                self.fps
            ));
        }
        if !BUFFERS.contains(&self.buffers) {
            return Err(format!(
                "buffers: must be {}..={}, got {}",
                BUFFERS.start(),
                BUFFERS.end(),
                self.buffers
            ));
        }
        if !TIMEOUT_MS.contains(&self.timeout_ms) {
            return Err(format!(
                "timeout_ms: must be {}..={}, got {}",
                TIMEOUT_MS.start(),
                TIMEOUT_MS.end(),
                self.timeout_ms
            ));
        }
        Ok(())
    }

    fn timeout(&self) -> Duration {
        Duration::from_millis(self.timeout_ms)
    }
}

/// A V4L2 failure on the device at `path`, with a hint chosen from it.
fn error(path: &str, kind: ErrorKind, message: impl std::fmt::Display) -> Error {
    Error::new(kind, format!("camera {path}: {message}"))
}

/// An I/O failure during `what`, with a hint chosen from the error.
fn io_error(path: &str, what: &str, e: io::Error) -> Error {
    let kind = io_error_kind(&e);
    let hint = match (kind, e.kind(), e.raw_os_error()) {
        (ErrorKind::Disconnected, _, _) => Some(
            "is the camera plugged in and the path right? (see `ls /dev/v4l/by-id/ /dev/video*`)",
        ),
        (_, io::ErrorKind::PermissionDenied, _) => {
            Some("add the user running wiperd to the 'video' group")
        }
        (_, _, Some(libc::EBUSY)) => Some("another program is using the camera, stop it first"),
        (ErrorKind::Timeout, _, _) => Some("the camera is not delivering frames"),
        _ => None,
    };
    let error = Error::with_source(kind, format!("camera {path}: {what}"), e);
    match hint {
        Some(hint) => error.with_hint(hint),
        None => error,
    }
}

fn fourcc_name(code: u32) -> String {
    code.to_le_bytes()
        .iter()
        .map(|&b| if b.is_ascii_graphic() { b as char } else { '?' })
        .collect()
}

/// The wire format a fourcc stands for, if we can convert it.
fn pixel_format_of(code: u32) -> Option<PixelFormat> {
    match &code.to_le_bytes() {
        b"YUYV" => Some(PixelFormat::Yuyv),
        // Some drivers announce Motion-JPEG as JPEG; the frames are the same.
        b"MJPG" | b"JPEG" => Some(PixelFormat::Mjpg),
        b"RGB3" => Some(PixelFormat::Rgb3),
        _ => None,
    }
}

/// Uncompressed formats first: JPEG artefacts would show up as differences
/// between the two frames of a pair.
const PREFERENCE: [PixelFormat; 3] = [PixelFormat::Yuyv, PixelFormat::Rgb3, PixelFormat::Mjpg];

/// The offered fourccs we can use, best first, the preferred one leading.
fn candidates(offered: &[u32], preferred: Option<PixelFormat>) -> Vec<(PixelFormat, u32)> {
    let mut order: Vec<PixelFormat> = preferred.into_iter().collect();
    order.extend(PREFERENCE.iter().filter(|f| Some(**f) != preferred));
    order
        .into_iter()
        .filter_map(|want| {
            offered
                .iter()
                .find(|&&code| pixel_format_of(code) == Some(want))
                .map(|&c| (want, c))
        })
        .collect()
}

/// 1/fps as a frame interval fraction, to the millisecond-frame precision.
fn frame_interval(fps: f64) -> (u32, u32) {
    fn gcd(a: u32, b: u32) -> u32 {
        if b == 0 { a } else { gcd(b, a % b) }
    }
    let numerator = 1000;
    let denominator = (fps * 1000.0).round().clamp(1.0, MAX_FPS * 1000.0) as u32;
    let g = gcd(numerator, denominator);
    (numerator / g, denominator / g)
}

/// Extends the driver's 32-bit frame counter to 64 bits, staying monotonic
/// across wrap-around and across a stream restart (which resets it).
#[derive(Debug, Default, Clone, Copy)]
struct SequenceCounter {
    last: Option<u32>,
    epoch: u64,
}

impl SequenceCounter {
    fn extend(&mut self, raw: u32) -> u64 {
        if self.last.is_some_and(|last| raw <= last) {
            self.epoch += 1 << 32;
        }
        self.last = Some(raw);
        self.epoch + u64::from(raw)
    }
}

/// A V4L2 capture device. Opening negotiates the format; streaming starts
/// with [`Camera::start`] (or the first [`Camera::next_frame`]).
#[derive(Debug)]
pub struct V4l2Camera {
    settings: V4l2Settings,
    /// The open device; `None` after a reopen failed.
    device: Option<Device>,
    /// The mmap buffers, while streaming.
    ring: Option<BufferRing>,
    capture: Capture,
}

impl V4l2Camera {
    /// Opens `path` (`/dev/video0`, `/dev/v4l/by-id/...`) and negotiates size,
    /// frame rate and pixel format.
    pub fn open(path: &str, settings: &V4l2Settings) -> Result<V4l2Camera> {
        let (device, format, stride) = negotiate(path, settings)?;
        Ok(V4l2Camera {
            settings: settings.clone(),
            device: Some(device),
            ring: None,
            capture: Capture::new(path, format, stride, settings.timeout()),
        })
    }

    /// Frames skipped because their data was corrupt (bad JPEG, short
    /// buffer, driver error flag) since the camera was opened.
    pub fn corrupt_frames(&self) -> u64 {
        self.capture.corrupt_frames
    }

    /// The device path this camera was opened with.
    pub fn path(&self) -> &str {
        &self.capture.path
    }

    fn device(&self) -> Result<&Device> {
        self.device.as_ref().ok_or_else(|| {
            error(
                &self.capture.path,
                ErrorKind::Disconnected,
                "not open; reopen it",
            )
        })
    }
}

/// Opens `path`, checks it is a streaming capture node and negotiates size,
/// frame rate and pixel format: the device, its format and its row stride.
fn negotiate(path: &str, settings: &V4l2Settings) -> Result<(Device, FrameFormat, usize)> {
    settings.validate().map_err(|m| {
        error(
            path,
            ErrorKind::InvalidInput,
            format!("invalid settings: {m}"),
        )
    })?;
    let device = Device::open(path).map_err(|e| io_error(path, "cannot open", e))?;
    let caps = device.query_caps().map_err(|e| match e.raw_os_error() {
            Some(libc::ENOTTY) | Some(libc::EINVAL) => error(
                path,
                ErrorKind::InvalidInput,
                "not a V4L2 device (VIDIOC_QUERYCAP refused); give the camera's /dev/videoN or /dev/v4l/by-id/ path",
            ),
            _ => io_error(path, "VIDIOC_QUERYCAP", e),
        })?;
    let needed = v4l::v4l_sys::V4L2_CAP_VIDEO_CAPTURE | v4l::v4l_sys::V4L2_CAP_STREAMING;
    if caps.device_caps & needed != needed {
        return Err(error(
            path,
            ErrorKind::InvalidInput,
            format!(
                "{} ({}) is not a single-planar capture node with streaming I/O; \
                     USB cameras also create metadata nodes, try the neighbouring /dev/videoN",
                caps.card, caps.driver
            ),
        ));
    }
    let offered = device
        .pixel_formats()
        .map_err(|e| io_error(path, "VIDIOC_ENUM_FMT", e))?;
    let choices = candidates(&offered, settings.pixel_format);
    if choices.is_empty() {
        let names: Vec<String> = offered.iter().map(|&c| fourcc_name(c)).collect();
        return Err(error(
            path,
            ErrorKind::InvalidInput,
            format!(
                "offers none of YUYV, MJPG, RGB3 (it offers: {})",
                names.join(", ")
            ),
        ));
    }
    if let Some(want) = settings.pixel_format
        && choices[0].0 != want
    {
        tracing::warn!(path, ?want, using = ?choices[0].0, "camera does not offer the configured pixel format");
    }

    let mut negotiated = None;
    for &(pixel_format, code) in &choices {
        let got = match device.set_format(settings.width, settings.height, code) {
            Ok(got) => got,
            // Some drivers refuse a format they offered at this size
            // instead of adjusting it: try the next one.
            Err(e) if e.raw_os_error() == Some(libc::EINVAL) => {
                tracing::debug!(path, format = %fourcc_name(code), "driver refused the format");
                continue;
            }
            Err(e) => return Err(io_error(path, "VIDIOC_S_FMT", e)),
        };
        if got.fourcc == code {
            negotiated = Some((pixel_format, got));
            break;
        }
        tracing::debug!(path, asked = %fourcc_name(code), got = %fourcc_name(got.fourcc), "driver changed the format");
    }
    let Some((pixel_format, pix)) = negotiated else {
        return Err(error(
            path,
            ErrorKind::Protocol,
            "the driver accepted none of its own offered formats",
        ));
    };
    if convert::rgb_len(pix.width, pix.height).is_err() {
        return Err(error(
            path,
            ErrorKind::Protocol,
            format!(
                "the driver chose an unusable size {}x{}",
                pix.width, pix.height
            ),
        ));
    }
    if (pix.width, pix.height) != (settings.width, settings.height) {
        tracing::warn!(
            path,
            asked = %format!("{}x{}", settings.width, settings.height),
            got = %format!("{}x{}", pix.width, pix.height),
            "camera does not offer the configured size; using the nearest"
        );
    }
    let packed_stride = match pixel_format {
        PixelFormat::Yuyv => convert::yuyv_row_bytes(pix.width),
        PixelFormat::Rgb3 | PixelFormat::Mjpg => pix.width as usize * 3,
    };
    let stride = (pix.bytes_per_line as usize).max(packed_stride);

    let (numerator, denominator) = frame_interval(settings.fps);
    let fps = match device.set_frame_interval(numerator, denominator) {
        Ok(Some((n, d))) => f64::from(d) / f64::from(n),
        Ok(None) => {
            tracing::debug!(
                path,
                "driver has no frame-rate control; assuming the configured rate"
            );
            settings.fps
        }
        Err(e) => return Err(io_error(path, "VIDIOC_S_PARM", e)),
    };
    let format = FrameFormat {
        width: pix.width,
        height: pix.height,
        pixel_format,
        fps,
    };
    tracing::info!(path, card = %caps.card, ?format, "camera opened");
    Ok((device, format, stride))
}

/// What the capture loop needs from the driver: the ioctl layer on a real
/// camera, a script in the tests.
trait BufferSource {
    /// Waits at most `timeout` for a filled buffer; false if none came.
    fn wait_readable(&self, timeout: Duration) -> io::Result<bool>;
    /// A filled buffer, `None` if none is ready after all.
    fn dequeue(&self) -> io::Result<Option<Dequeued>>;
    /// The bytes of a dequeued buffer.
    fn data<'a>(&'a self, buf: &'a Dequeued) -> &'a [u8];
    /// Gives a buffer back to the driver.
    fn queue(&self, buf: Dequeued) -> io::Result<()>;
}

/// The real device and its buffer ring.
struct Live<'a> {
    device: &'a Device,
    ring: &'a BufferRing,
}

impl BufferSource for Live<'_> {
    fn wait_readable(&self, timeout: Duration) -> io::Result<bool> {
        self.device.wait_readable(timeout)
    }
    fn dequeue(&self) -> io::Result<Option<Dequeued>> {
        self.ring.dequeue(self.device)
    }
    fn data<'a>(&'a self, buf: &'a Dequeued) -> &'a [u8] {
        self.ring.data(buf)
    }
    fn queue(&self, buf: Dequeued) -> io::Result<()> {
        self.ring.queue(self.device, buf)
    }
}

/// The capture state machine: turns dequeued buffers into frames, skipping
/// stale and corrupt ones, within the timeout. Independent of the ioctls.
#[derive(Debug)]
struct Capture {
    path: String,
    format: FrameFormat,
    /// Bytes per row on the wire (uncompressed formats).
    stride: usize,
    timeout: Duration,
    discard_before: Option<Timestamp>,
    corrupt_frames: u64,
    sequence: SequenceCounter,
}

impl Capture {
    fn new(path: &str, format: FrameFormat, stride: usize, timeout: Duration) -> Capture {
        Capture {
            path: path.to_owned(),
            format,
            stride,
            timeout,
            discard_before: None,
            corrupt_frames: 0,
            sequence: SequenceCounter::default(),
        }
    }

    /// Converts a dequeued buffer; an error if its data is corrupt.
    fn convert(&self, data: &[u8]) -> Result<image::RgbImage, convert::ConvertError> {
        let FrameFormat {
            width,
            height,
            pixel_format,
            ..
        } = self.format;
        let mut rgb = vec![0u8; convert::rgb_len(width, height)?];
        match pixel_format {
            PixelFormat::Yuyv => {
                convert::yuyv_to_rgb_strided(data, width, height, self.stride, &mut rgb)?
            }
            PixelFormat::Rgb3 => {
                convert::rgb3_copy_strided(data, width, height, self.stride, &mut rgb)?
            }
            PixelFormat::Mjpg => convert::mjpeg_to_rgb(data, width, height, &mut rgb)?,
        }
        // The length was checked by rgb_len, so from_raw cannot fail.
        image::RgbImage::from_raw(width, height, rgb)
            .ok_or(convert::ConvertError::BadSize { width, height })
    }

    /// Turns a dequeued buffer into a frame, or says why it is skipped.
    fn take(&mut self, data: &[u8], buf: &Dequeued) -> Taken {
        let timestamp = buf.monotonic.map(Timestamp).unwrap_or_else(Timestamp::now);
        if self.discard_before.is_some_and(|limit| timestamp < limit) {
            return Taken::Stale;
        }
        if buf.flags & v4l::v4l_sys::V4L2_BUF_FLAG_ERROR != 0 || buf.bytes_used == 0 {
            return Taken::Corrupt("driver flagged the buffer as damaged".into());
        }
        match self.convert(data) {
            Ok(image) => {
                let age = Timestamp::now().since(timestamp);
                let wall_time = SystemTime::now()
                    .checked_sub(age)
                    .unwrap_or_else(SystemTime::now);
                let sequence = self.sequence.extend(buf.sequence);
                Taken::Frame(Frame {
                    image,
                    timestamp,
                    wall_time,
                    sequence,
                })
            }
            Err(e) => Taken::Corrupt(e.to_string()),
        }
    }

    /// The next usable frame from `source`, waiting at most the timeout.
    fn next_frame(&mut self, source: &impl BufferSource) -> Result<Frame> {
        let deadline = Instant::now() + self.timeout;
        let (mut stale, mut corrupt) = (0u32, 0u32);
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            let ready = source
                .wait_readable(left)
                .map_err(|e| io_error(&self.path, "poll", e))?;
            let buf = if ready {
                source
                    .dequeue()
                    .map_err(|e| io_error(&self.path, "VIDIOC_DQBUF", e))?
            } else {
                None
            };
            let Some(buf) = buf else {
                if Instant::now() >= deadline {
                    return Err(error(
                        &self.path,
                        ErrorKind::Timeout,
                        format!(
                            "no usable frame within {} ms ({stale} stale and {corrupt} corrupt skipped); \
                             check the camera and its cable, or raise timeout_ms",
                            self.timeout.as_millis()
                        ),
                    ));
                }
                // Readable but nothing to dequeue: poll woke us for an event
                // without a frame. Avoid a busy loop.
                if ready {
                    std::thread::sleep(Duration::from_millis(1));
                }
                continue;
            };
            let taken = self.take(source.data(&buf), &buf);
            // The buffer goes back to the driver whatever we made of it.
            source
                .queue(buf)
                .map_err(|e| io_error(&self.path, "VIDIOC_QBUF", e))?;
            match taken {
                Taken::Frame(frame) => return Ok(frame),
                Taken::Stale => stale += 1,
                Taken::Corrupt(why) => {
                    corrupt += 1;
                    self.corrupt_frames += 1;
                    tracing::debug!(path = %self.path, %why, total = self.corrupt_frames, "corrupt frame skipped");
                }
            }
        }
    }
}

enum Taken {
    Frame(Frame),
    Stale,
    Corrupt(String),
}

impl Camera for V4l2Camera {
    fn start(&mut self) -> Result<()> {
        if self.ring.is_none() {
            let path = &self.capture.path;
            let ring = BufferRing::start(self.device()?, self.settings.buffers)
                .map_err(|e| io_error(path, "cannot start streaming", e))?;
            tracing::debug!(%path, buffers = ring.len(), "streaming");
            self.ring = Some(ring);
        }
        Ok(())
    }

    fn stop(&mut self) -> Result<()> {
        match (self.ring.take(), &self.device) {
            (Some(ring), Some(device)) => ring
                .release(device)
                .map_err(|e| io_error(&self.capture.path, "cannot stop streaming", e)),
            _ => Ok(()),
        }
    }

    fn next_frame(&mut self) -> Result<Frame> {
        self.start()?;
        let Some(ring) = &self.ring else {
            return Err(error(
                &self.capture.path,
                ErrorKind::Other,
                "streaming did not start",
            ));
        };
        let Some(device) = &self.device else {
            return Err(self.device().unwrap_err());
        };
        self.capture.next_frame(&Live { device, ring })
    }

    fn discard_before(&mut self, instant: Timestamp) {
        self.capture.discard_before = Some(instant);
    }

    fn format(&self) -> FrameFormat {
        self.capture.format
    }

    fn reopen(&mut self) -> Result<()> {
        // Close the old descriptor first: some drivers refuse a second open.
        let _ = self.stop();
        self.device = None;
        let (device, format, stride) = negotiate(&self.capture.path, &self.settings)?;
        self.device = Some(device);
        // The frame counter and the discard limit carry over: the sequence
        // stays monotonic across the restart.
        self.capture.format = format;
        self.capture.stride = stride;
        self.start()
    }
}

impl Drop for V4l2Camera {
    fn drop(&mut self) {
        // A camera that is already gone cannot be stopped; nothing to report.
        let _ = self.stop();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn fourcc(code: &[u8; 4]) -> u32 {
        u32::from_le_bytes(*code)
    }

    /// A scripted driver: each step is what the next poll/dequeue sees.
    enum Step {
        /// poll wakes without a frame (a signal, say).
        Nothing,
        /// A filled buffer: index into `Script::buffers`, timestamp, flags.
        Buffer(usize, Option<Duration>, u32),
        /// DQBUF fails with this errno.
        Fail(i32),
    }

    struct Script {
        buffers: Vec<Vec<u8>>,
        steps: std::cell::RefCell<std::collections::VecDeque<Step>>,
        requeued: std::cell::RefCell<Vec<usize>>,
        sequence: std::cell::Cell<u32>,
    }

    impl Script {
        fn new(buffers: Vec<Vec<u8>>, steps: Vec<Step>) -> Script {
            Script {
                buffers,
                steps: std::cell::RefCell::new(steps.into()),
                requeued: Default::default(),
                sequence: Default::default(),
            }
        }
    }

    impl BufferSource for Script {
        fn wait_readable(&self, timeout: Duration) -> io::Result<bool> {
            let mut steps = self.steps.borrow_mut();
            match steps.front() {
                // Script over: a silent camera.
                None => {
                    std::thread::sleep(timeout);
                    Ok(false)
                }
                Some(Step::Nothing) => {
                    steps.pop_front();
                    Ok(false)
                }
                Some(_) => Ok(true),
            }
        }

        fn dequeue(&self) -> io::Result<Option<Dequeued>> {
            match self.steps.borrow_mut().pop_front() {
                Some(Step::Buffer(index, monotonic, flags)) => {
                    let sequence = self.sequence.get();
                    self.sequence.set(sequence + 1);
                    Ok(Some(Dequeued::scripted(
                        index,
                        self.buffers[index].len(),
                        flags,
                        monotonic,
                        sequence,
                    )))
                }
                Some(Step::Fail(errno)) => Err(io::Error::from_raw_os_error(errno)),
                Some(Step::Nothing) | None => Ok(None),
            }
        }

        fn data<'a>(&'a self, buf: &'a Dequeued) -> &'a [u8] {
            &self.buffers[buf.index()][..buf.bytes_used]
        }

        fn queue(&self, buf: Dequeued) -> io::Result<()> {
            self.requeued.borrow_mut().push(buf.index());
            Ok(())
        }
    }

    fn capture(pixel_format: PixelFormat, width: u32, height: u32, timeout_ms: u64) -> Capture {
        let format = FrameFormat {
            width,
            height,
            pixel_format,
            fps: 30.0,
        };
        let stride = match pixel_format {
            PixelFormat::Yuyv => convert::yuyv_row_bytes(width),
            _ => width as usize * 3,
        };
        Capture::new(
            "/dev/video-test",
            format,
            stride,
            Duration::from_millis(timeout_ms),
        )
    }

    fn secs(s: u64) -> Option<Duration> {
        Some(Duration::from_secs(s))
    }

    fn jpeg(width: u32, height: u32, rgb: [u8; 3]) -> Vec<u8> {
        let image = image::RgbImage::from_pixel(width, height, image::Rgb(rgb));
        let mut bytes = Vec::new();
        image
            .write_with_encoder(image::codecs::jpeg::JpegEncoder::new_with_quality(
                &mut bytes, 95,
            ))
            .unwrap();
        bytes
    }

    #[test]
    fn yuyv_buffer_becomes_a_stamped_frame() {
        // 2x1: black then white.
        let script = Script::new(
            vec![vec![16, 128, 235, 128]],
            vec![Step::Nothing, Step::Buffer(0, secs(7), 0)],
        );
        let mut cap = capture(PixelFormat::Yuyv, 2, 1, 1000);
        let frame = cap.next_frame(&script).unwrap();
        assert_eq!(frame.image.as_raw(), &vec![0, 0, 0, 255, 255, 255]);
        assert_eq!(frame.timestamp, Timestamp(Duration::from_secs(7)));
        assert_eq!(frame.sequence, 0);
        assert_eq!(*script.requeued.borrow(), vec![0]);
    }

    #[test]
    fn corrupt_jpeg_is_skipped_and_counted() {
        let good = jpeg(16, 8, [200, 40, 40]);
        let mut truncated = good.clone();
        truncated.truncate(30);
        let script = Script::new(
            vec![b"garbage".to_vec(), truncated, good],
            vec![
                Step::Buffer(0, secs(1), 0),
                Step::Buffer(1, secs(2), 0),
                Step::Buffer(2, secs(3), 0),
            ],
        );
        let mut cap = capture(PixelFormat::Mjpg, 16, 8, 1000);
        let frame = cap.next_frame(&script).unwrap();
        assert_eq!(frame.timestamp, Timestamp(Duration::from_secs(3)));
        let px = frame.image.get_pixel(5, 5).0;
        assert!(
            px[0].abs_diff(200) <= 4 && px[1].abs_diff(40) <= 4,
            "{px:?}"
        );
        assert_eq!(cap.corrupt_frames, 2);
        // Every dequeued buffer went back to the driver, corrupt ones too.
        assert_eq!(*script.requeued.borrow(), vec![0, 1, 2]);
    }

    #[test]
    fn damaged_and_short_buffers_are_corrupt() {
        let script = Script::new(
            vec![vec![16, 128, 16, 128], vec![16, 128], vec![]],
            vec![
                Step::Buffer(0, secs(1), v4l::v4l_sys::V4L2_BUF_FLAG_ERROR),
                Step::Buffer(1, secs(2), 0),
                Step::Buffer(2, secs(3), 0),
                Step::Buffer(0, secs(4), 0),
            ],
        );
        let mut cap = capture(PixelFormat::Yuyv, 2, 1, 1000);
        assert_eq!(
            cap.next_frame(&script).unwrap().timestamp,
            Timestamp(Duration::from_secs(4))
        );
        assert_eq!(cap.corrupt_frames, 3);
    }

    #[test]
    fn frames_before_discard_instant_are_skipped() {
        let script = Script::new(
            vec![vec![16, 128, 16, 128]],
            vec![
                Step::Buffer(0, secs(9), 0),
                Step::Buffer(0, secs(10), 0),
                Step::Buffer(0, secs(11), 0),
            ],
        );
        let mut cap = capture(PixelFormat::Yuyv, 2, 1, 1000);
        cap.discard_before = Some(Timestamp(Duration::from_secs(10)));
        // A frame exactly at the instant counts as fresh.
        assert_eq!(
            cap.next_frame(&script).unwrap().timestamp,
            Timestamp(Duration::from_secs(10))
        );
        assert_eq!(cap.corrupt_frames, 0, "stale frames are not corrupt");
        assert_eq!(*script.requeued.borrow(), vec![0, 0]);
    }

    #[test]
    fn silent_camera_times_out() {
        let script = Script::new(vec![], vec![]);
        let mut cap = capture(PixelFormat::Yuyv, 2, 1, 40);
        let started = Instant::now();
        let e = cap.next_frame(&script).unwrap_err();
        let waited = started.elapsed();
        assert_eq!(e.kind(), ErrorKind::Timeout);
        // Not before the timeout; how long after is the scheduler's.
        assert!(waited >= Duration::from_millis(40), "{waited:?}");
        assert!(e.to_string().contains("within 40 ms"), "{e}");
    }

    #[test]
    fn only_corrupt_frames_also_time_out() {
        let steps = (0..20).map(|i| Step::Buffer(0, secs(i), 0)).collect();
        let script = Script::new(vec![b"junk".to_vec()], steps);
        let mut cap = capture(PixelFormat::Mjpg, 8, 8, 40);
        let e = cap.next_frame(&script).unwrap_err();
        assert_eq!(e.kind(), ErrorKind::Timeout);
        assert!(e.to_string().contains("20 corrupt"), "{e}");
        assert_eq!(cap.corrupt_frames, 20);
    }

    #[test]
    fn unplugged_camera_reads_as_disconnected() {
        for errno in [libc::ENODEV, libc::EIO] {
            let script = Script::new(vec![], vec![Step::Fail(errno)]);
            let mut cap = capture(PixelFormat::Yuyv, 2, 1, 1000);
            let e = cap.next_frame(&script).unwrap_err();
            assert_eq!(e.kind(), ErrorKind::Disconnected, "errno {errno}: {e}");
            assert!(e.to_string().contains("/dev/video-test"), "{e}");
        }
    }

    #[test]
    fn sequence_numbers_follow_the_driver() {
        let script = Script::new(
            vec![vec![16, 128, 16, 128]],
            vec![Step::Buffer(0, secs(1), 0), Step::Buffer(0, secs(2), 0)],
        );
        let mut cap = capture(PixelFormat::Yuyv, 2, 1, 1000);
        let a = cap.next_frame(&script).unwrap();
        let b = cap.next_frame(&script).unwrap();
        assert_eq!((a.sequence, b.sequence), (0, 1));
        assert!(b.wall_time >= a.wall_time);
    }

    proptest::proptest! {
        /// Whatever the driver does, next_frame returns (no panic, no hang),
        /// hands back every buffer it dequeued, and counts every corrupt one.
        #[test]
        fn capture_loop_survives_any_driver(
            steps in proptest::collection::vec((0u8..6, 0usize..3, 0u64..20), 0..12),
            discard in proptest::option::of(0u64..20),
        ) {
            let buffers = vec![vec![16, 128, 235, 128], vec![1, 2], b"abc".to_vec()];
            let script_steps: Vec<Step> = steps
                .iter()
                .map(|&(kind, index, t)| match kind {
                    0 => Step::Nothing,
                    1 => Step::Fail(libc::ENODEV),
                    2 => Step::Buffer(index, None, 0),
                    3 => Step::Buffer(index, secs(t), v4l::v4l_sys::V4L2_BUF_FLAG_ERROR),
                    _ => Step::Buffer(index, secs(t), 0),
                })
                .collect();
            let dequeues = script_steps.iter().filter(|s| matches!(s, Step::Buffer(..))).count();
            let script = Script::new(buffers, script_steps);
            let mut cap = capture(PixelFormat::Yuyv, 2, 1, 5);
            cap.discard_before = discard.map(|d| Timestamp(Duration::from_secs(d)));
            let mut frames = 0;
            loop {
                match cap.next_frame(&script) {
                    Ok(frame) => {
                        frames += 1;
                        proptest::prop_assert_eq!(frame.image.as_raw(), &vec![0, 0, 0, 255, 255, 255]);
                        if let Some(limit) = cap.discard_before {
                            proptest::prop_assert!(frame.timestamp >= limit);
                        }
                    }
                    Err(e) if e.kind() == ErrorKind::Timeout => break,
                    Err(e) => proptest::prop_assert_eq!(e.kind(), ErrorKind::Disconnected),
                }
            }
            let requeued = script.requeued.borrow().len();
            proptest::prop_assert_eq!(requeued, dequeues);
            proptest::prop_assert!(frames as u64 + cap.corrupt_frames <= dequeues as u64);
        }
    }

    #[test]
    fn default_settings_are_valid() {
        let s = V4l2Settings::default();
        assert_eq!(
            (s.width, s.height, s.fps, s.buffers, s.timeout_ms),
            (640, 480, 30.0, 4, 2000)
        );
        assert_eq!(s.pixel_format, None);
        s.validate().unwrap();
    }

    #[test]
    fn validation_names_the_field() {
        let base = V4l2Settings::default();
        let cases: [(V4l2Settings, &str); 8] = [
            (
                V4l2Settings {
                    width: 0,
                    ..base.clone()
                },
                "width",
            ),
            (
                V4l2Settings {
                    height: 40_000,
                    ..base.clone()
                },
                "height",
            ),
            (
                V4l2Settings {
                    fps: 0.0,
                    ..base.clone()
                },
                "fps",
            ),
            (
                V4l2Settings {
                    fps: f64::NAN,
                    ..base.clone()
                },
                "fps",
            ),
            (
                V4l2Settings {
                    fps: 5000.0,
                    ..base.clone()
                },
                "fps",
            ),
            (
                V4l2Settings {
                    buffers: 1,
                    ..base.clone()
                },
                "buffers",
            ),
            (
                V4l2Settings {
                    buffers: 33,
                    ..base.clone()
                },
                "buffers",
            ),
            (
                V4l2Settings {
                    timeout_ms: 0,
                    ..base.clone()
                },
                "timeout_ms",
            ),
        ];
        for (settings, field) in cases {
            let message = settings.validate().unwrap_err();
            assert!(message.starts_with(field), "{field}: {message}");
        }
    }

    #[test]
    fn format_preference() {
        let (yuyv, mjpg, jpeg, rgb3, h264) = (
            fourcc(b"YUYV"),
            fourcc(b"MJPG"),
            fourcc(b"JPEG"),
            fourcc(b"RGB3"),
            fourcc(b"H264"),
        );
        let offered = [h264, mjpg, yuyv];
        assert_eq!(
            candidates(&offered, None),
            vec![(PixelFormat::Yuyv, yuyv), (PixelFormat::Mjpg, mjpg)]
        );
        assert_eq!(
            candidates(&offered, Some(PixelFormat::Mjpg))[0],
            (PixelFormat::Mjpg, mjpg)
        );
        // A preferred format the camera lacks falls back to the usual order.
        assert_eq!(
            candidates(&offered, Some(PixelFormat::Rgb3))[0],
            (PixelFormat::Yuyv, yuyv)
        );
        assert_eq!(
            candidates(&[jpeg, rgb3], None),
            vec![(PixelFormat::Rgb3, rgb3), (PixelFormat::Mjpg, jpeg)]
        );
        assert!(candidates(&[h264], None).is_empty());
        assert_eq!(fourcc_name(yuyv), "YUYV");
        assert_eq!(fourcc_name(0x0000_4142), "BA??");
    }

    #[test]
    fn frame_interval_fractions() {
        assert_eq!(frame_interval(30.0), (1, 30));
        assert_eq!(frame_interval(15.0), (1, 15));
        assert_eq!(frame_interval(29.97), (100, 2997));
        assert_eq!(frame_interval(7.5), (2, 15));
        let (n, d) = frame_interval(0.5);
        assert_eq!(f64::from(d) / f64::from(n), 0.5);
    }

    #[test]
    fn sequence_stays_monotonic() {
        let mut s = SequenceCounter::default();
        assert_eq!(s.extend(u32::MAX - 1), u64::from(u32::MAX - 1));
        assert_eq!(s.extend(u32::MAX), u64::from(u32::MAX));
        // Wrap-around.
        assert_eq!(s.extend(0), 1 << 32);
        assert_eq!(s.extend(5), (1 << 32) + 5);
        // Stream restarted: the driver counts from 0 again.
        let after_restart = s.extend(0);
        assert!(after_restart > (1 << 32) + 5);
    }

    #[test]
    fn missing_device_is_disconnected_and_named() {
        let path = "/dev/video-wiperd-test-missing";
        let e = V4l2Camera::open(path, &V4l2Settings::default()).unwrap_err();
        assert_eq!(e.kind(), ErrorKind::Disconnected);
        assert!(e.context().starts_with(&format!("camera {path}:")), "{e}");
        let text = e.to_string();
        assert!(text.contains(path) && text.contains("plugged in"), "{text}");
    }

    #[test]
    fn non_v4l2_files_are_refused() {
        for path in ["/dev/null", "/dev/zero"] {
            let e = V4l2Camera::open(path, &V4l2Settings::default()).unwrap_err();
            assert_eq!(e.kind(), ErrorKind::InvalidInput, "{path}: {e}");
            assert!(e.to_string().contains("not a V4L2 device"), "{e}");
        }
        let dir = std::env::temp_dir();
        let e = V4l2Camera::open(dir.to_str().unwrap(), &V4l2Settings::default()).unwrap_err();
        assert!(e.to_string().contains("cannot open"), "{e}");
    }

    #[test]
    fn invalid_settings_fail_before_opening() {
        let settings = V4l2Settings {
            buffers: 0,
            ..V4l2Settings::default()
        };
        let e = V4l2Camera::open("/dev/null", &settings).unwrap_err();
        assert_eq!(e.kind(), ErrorKind::InvalidInput);
        assert!(e.to_string().contains("buffers"), "{e}");
    }

    #[test]
    fn io_error_hints() {
        let denied = io::Error::from_raw_os_error(libc::EACCES);
        assert!(
            io_error("/dev/video0", "cannot open", denied)
                .to_string()
                .contains("'video' group")
        );
        let busy = io::Error::from_raw_os_error(libc::EBUSY);
        assert!(
            io_error("/dev/video0", "VIDIOC_S_FMT", busy)
                .to_string()
                .contains("another program")
        );
        let gone = io::Error::from_raw_os_error(libc::ENODEV);
        assert_eq!(
            io_error("/dev/video0", "VIDIOC_DQBUF", gone).kind(),
            ErrorKind::Disconnected
        );
    }
}
