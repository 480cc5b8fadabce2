//! The camera capability.

use crate::error::Result;
use crate::time::Timestamp;
use std::time::SystemTime;

/// Pixel formats a camera may deliver on the wire. Frames handed to callers
/// are always RGB8.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum PixelFormat {
    /// Packed YUV 4:2:2 (V4L2 `YUYV`).
    Yuyv,
    /// Motion JPEG (V4L2 `MJPG`).
    Mjpg,
    /// Packed RGB 8:8:8 (V4L2 `RGB3`).
    Rgb3,
}

/// What the camera delivers.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FrameFormat {
    /// Frame width, pixels.
    pub width: u32,
    /// Frame height, pixels.
    pub height: u32,
    /// The wire format negotiated with the device.
    pub pixel_format: PixelFormat,
    /// Frames per second negotiated with the device.
    pub fps: f64,
}

/// One captured frame, converted to RGB8.
#[derive(Debug, Clone)]
pub struct Frame {
    /// The frame, RGB8.
    pub image: image::RgbImage,
    /// When the driver says the frame was captured (`CLOCK_MONOTONIC`).
    pub timestamp: Timestamp,
    /// Wall-clock time of capture, for file names and logs.
    pub wall_time: SystemTime,
    /// The driver's frame sequence number.
    pub sequence: u64,
}

/// A camera that streams RGB frames.
///
/// Blocking by design: a driver waits at most its configured timeout in any
/// call. The daemon runs cameras on a thread of their own. Object-safe, so
/// the daemon holds a `Box<dyn Camera>`.
pub trait Camera: Send {
    /// Starts streaming. Calling it while streaming is a no-op.
    fn start(&mut self) -> Result<()>;

    /// Stops streaming and releases the buffers.
    fn stop(&mut self) -> Result<()>;

    /// The next frame, waiting at most the driver's timeout (an error of kind
    /// `Timeout`). Frames older than the last [`Camera::discard_before`] are
    /// skipped.
    fn next_frame(&mut self) -> Result<Frame>;

    /// From now on, skip frames whose capture timestamp is before `instant`:
    /// after a pan move, the frames already buffered were exposed while the
    /// camera was turning.
    fn discard_before(&mut self, instant: Timestamp);

    /// The negotiated format.
    fn format(&self) -> FrameFormat;

    /// Closes the device, opens it again and starts streaming: after an
    /// error of kind `Disconnected` (camera unplugged and back) or a camera
    /// that stopped delivering. On failure the camera stays closed, and
    /// [`Camera::next_frame`] fails with `Disconnected` until a reopen
    /// succeeds.
    fn reopen(&mut self) -> Result<()>;
}
