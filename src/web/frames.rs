//! The page's pictures: the latest written frame as JPEG, raw, restored or
//! its glass map, taken from what the write stage already made (no extra
//! restoration). Each kind keeps its last encoding, shared by every
//! client, and is re-encoded at most once per [`FrameCache`] interval and
//! only for a new frame; the encoding runs on a blocking thread.

use crate::daemon::observe::Observed;
use bytes::Bytes;
use image::{GrayImage, Rgb, RgbImage};
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Duration;
use tokio::sync::Mutex;
use tokio::time::Instant;

/// Which picture of a frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Kind {
    /// As captured.
    Raw,
    /// As written (restored, or as captured when it could not be).
    Restored,
    /// The glass noise found, red on black (the page blends it over).
    Glass,
}

impl Kind {
    fn index(self) -> usize {
        match self {
            Kind::Raw => 0,
            Kind::Restored => 1,
            Kind::Glass => 2,
        }
    }
}

/// Names a written frame: its cycle and the driver's sequence number.
pub type FrameId = (u64, u64);

pub fn frame_id(frame: &Observed) -> FrameId {
    (frame.record.cycle, frame.record.sequence)
}

/// The page's label for a frame, e.g. `c12-s345`.
pub fn frame_label(id: FrameId) -> String {
    format!("c{}-s{}", id.0, id.1)
}

/// JPEG quality of the page's pictures: small enough for a phone.
pub const JPEG_QUALITY: u8 = 80;

/// The glass map as a picture: noise red, the rest black, so that a
/// `screen` blend over the frame shows only the noise.
pub fn glass_picture(noise: &GrayImage) -> RgbImage {
    RgbImage::from_fn(noise.width(), noise.height(), |x, y| {
        if noise.get_pixel(x, y).0[0] > 0 {
            Rgb([255, 40, 40])
        } else {
            Rgb([0, 0, 0])
        }
    })
}

pub fn encode_jpeg(image: &RgbImage, quality: u8) -> Result<Vec<u8>, image::ImageError> {
    let mut out = Vec::with_capacity(image.as_raw().len() / 8);
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut out, quality).encode_image(image)?;
    Ok(out)
}

/// The picture of `kind` for a frame (a glass map of nothing for a frame
/// that was not restored).
fn picture(frame: &Observed, kind: Kind) -> Arc<RgbImage> {
    match kind {
        Kind::Restored => frame.image.clone(),
        Kind::Raw => match &frame.raw {
            Some(raw) => Arc::new(raw.image.clone()),
            None => frame.image.clone(),
        },
        Kind::Glass => Arc::new(match &frame.noise {
            Some(noise) => glass_picture(noise),
            None => RgbImage::new(frame.image.width(), frame.image.height()),
        }),
    }
}

#[derive(Debug, Clone)]
struct Encoded {
    frame: FrameId,
    at: Instant,
    jpeg: Bytes,
}

/// The last JPEG of each kind, shared by all clients.
#[derive(Debug)]
pub struct FrameCache {
    slots: [Mutex<Option<Encoded>>; 3],
    min_interval: Duration,
    encodes: AtomicU64,
}

impl FrameCache {
    /// `min_interval`: the least time between two encodings of one kind
    /// (the page's refresh interval).
    pub fn new(min_interval: Duration) -> Self {
        FrameCache {
            slots: Default::default(),
            min_interval,
            encodes: AtomicU64::new(0),
        }
    }

    /// JPEGs encoded so far (every kind).
    pub fn encodes(&self) -> u64 {
        self.encodes.load(Ordering::Relaxed)
    }

    /// The JPEG of `kind` for `latest`, or the cached one while it is the
    /// same frame or younger than the interval; `None` before any frame.
    pub async fn jpeg(
        &self,
        kind: Kind,
        latest: Option<Arc<Observed>>,
    ) -> Option<(FrameId, Bytes)> {
        // One encoder per kind: concurrent requests wait for it rather than
        // each encoding the same frame.
        let mut slot = self.slots[kind.index()].lock().await;
        let fresh = |e: &Encoded| {
            latest.as_ref().is_none_or(|f| frame_id(f) == e.frame)
                || e.at.elapsed() < self.min_interval
        };
        if let Some(cached) = slot.as_ref().filter(|e| fresh(e)) {
            return Some((cached.frame, cached.jpeg.clone()));
        }
        let frame = latest?;
        let id = frame_id(&frame);
        let encoded =
            tokio::task::spawn_blocking(move || encode_jpeg(&picture(&frame, kind), JPEG_QUALITY))
                .await;
        match encoded {
            Ok(Ok(jpeg)) => {
                self.encodes.fetch_add(1, Ordering::Relaxed);
                let jpeg = Bytes::from(jpeg);
                *slot = Some(Encoded {
                    frame: id,
                    at: Instant::now(),
                    jpeg: jpeg.clone(),
                });
                Some((id, jpeg))
            }
            Ok(Err(e)) => {
                tracing::warn!(error = %e, "http: cannot encode a frame as JPEG");
                slot.as_ref().map(|e| (e.frame, e.jpeg.clone()))
            }
            Err(_) => slot.as_ref().map(|e| (e.frame, e.jpeg.clone())),
        }
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::daemon::output::FrameRecord;
    use std::time::SystemTime;

    pub(crate) fn observed(cycle: u64, shade: u8, noise: bool) -> Arc<Observed> {
        let record: FrameRecord = serde_json::from_str(&format!(
            r#"{{"time":"2026-12-15T05:00:00.000Z","cycle":{cycle},"sequence":{},"role":"rotated","file":"f","restored":{noise},"movers":[{{"bbox":[1,2,3,4],"pixels":9,"frame":"rotated"}}]}}"#,
            cycle * 2
        ))
        .unwrap();
        let image = RgbImage::from_pixel(16, 8, Rgb([shade, shade, shade]));
        Arc::new(Observed {
            record,
            wall_time: SystemTime::UNIX_EPOCH,
            image: Arc::new(image),
            raw: None,
            noise: noise.then(|| {
                Arc::new(GrayImage::from_fn(16, 8, |x, _| {
                    image::Luma([if x < 4 { 255 } else { 0 }])
                }))
            }),
        })
    }

    #[test]
    fn the_glass_picture_is_red_exactly_where_the_noise_is() {
        let noise = GrayImage::from_fn(4, 2, |x, y| image::Luma([if x == y { 255 } else { 0 }]));
        let p = glass_picture(&noise);
        for (x, y, px) in p.enumerate_pixels() {
            assert_eq!(px.0[0] == 255, x == y, "at {x},{y}");
        }
    }

    #[tokio::test(start_paused = true)]
    async fn encodes_each_kind_once_per_frame_and_at_most_once_per_interval() {
        let cache = FrameCache::new(Duration::from_millis(500));
        assert!(cache.jpeg(Kind::Raw, None).await.is_none());
        let first = observed(1, 10, true);
        let (id, jpeg) = cache
            .jpeg(Kind::Restored, Some(first.clone()))
            .await
            .unwrap();
        assert_eq!(id, (1, 2));
        assert_eq!(&jpeg[..2], &[0xFF, 0xD8], "a JPEG");
        for _ in 0..5 {
            cache
                .jpeg(Kind::Restored, Some(first.clone()))
                .await
                .unwrap();
        }
        assert_eq!(cache.encodes(), 1, "the same frame is encoded once");
        // A newer frame within the interval: the cached one is served.
        let second = observed(2, 200, true);
        let (id, _) = cache
            .jpeg(Kind::Restored, Some(second.clone()))
            .await
            .unwrap();
        assert_eq!((id, cache.encodes()), ((1, 2), 1));
        tokio::time::advance(Duration::from_millis(500)).await;
        let (id, _) = cache
            .jpeg(Kind::Restored, Some(second.clone()))
            .await
            .unwrap();
        assert_eq!((id, cache.encodes()), ((2, 4), 2));
        // Each kind has its own slot.
        let (_, glass) = cache.jpeg(Kind::Glass, Some(second)).await.unwrap();
        let decoded = image::load_from_memory(&glass).unwrap().to_rgb8();
        assert!(decoded.get_pixel(1, 4).0[0] > 200 && decoded.get_pixel(12, 4).0[0] < 50);
        assert_eq!(cache.encodes(), 3);
    }
}
