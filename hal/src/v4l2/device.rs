//! The thin unsafe layer: V4L2 ioctls on a device file and the mmap buffer
//! ring. Everything above it is safe code.
//!
//! We drive the ioctls ourselves (with the `v4l` crate's bindings) rather than
//! use `v4l::io::mmap::Stream`, because that stream re-queues a buffer that was
//! never dequeued after a timeout and panics in `Drop` when `STREAMOFF` fails.

use std::fs::{File, OpenOptions};
use std::io;
use std::os::fd::AsRawFd;
use std::os::raw::{c_int, c_void};
use std::os::unix::fs::OpenOptionsExt;
use std::ptr::NonNull;
use std::time::Duration;

use v4l::v4l_sys::{
    V4L2_BUF_FLAG_TIMESTAMP_MASK, V4L2_BUF_FLAG_TIMESTAMP_MONOTONIC,
    v4l2_buf_type_V4L2_BUF_TYPE_VIDEO_CAPTURE, v4l2_buffer, v4l2_capability,
    v4l2_field_V4L2_FIELD_NONE, v4l2_fmtdesc, v4l2_format, v4l2_memory_V4L2_MEMORY_MMAP,
    v4l2_requestbuffers, v4l2_streamparm,
};
use v4l::v4l2::{self, vidioc};

const CAPTURE: u32 = v4l2_buf_type_V4L2_BUF_TYPE_VIDEO_CAPTURE;
const MMAP: u32 = v4l2_memory_V4L2_MEMORY_MMAP;
/// Enumeration stops here even if a driver keeps answering.
const MAX_FORMATS: u32 = 64;

/// Runs one ioctl, retrying when a signal interrupts it.
///
/// # Safety
/// `arg` must be the structure type that `request` reads and writes.
unsafe fn xioctl<T>(fd: c_int, request: vidioc::_IOC_TYPE, arg: &mut T) -> io::Result<()> {
    loop {
        // SAFETY: `arg` is a live, exclusive reference to the type `request`
        // expects (the caller's contract), so the kernel reads and writes
        // within it.
        match unsafe { v4l2::ioctl(fd, request, arg as *mut T as *mut c_void) } {
            Err(e) if e.kind() == io::ErrorKind::Interrupted => continue,
            result => return result,
        }
    }
}

/// Plain-old-data structs of the V4L2 API: all-zero bytes are a valid
/// value (the kernel API's own way of initialising them).
///
/// # Safety
/// Implement only for types with no references, no `NonNull`, no enums with
/// a missing zero discriminant: every field valid as all-zero bytes.
unsafe trait Zeroable: Sized {}

// SAFETY: bindgen structs of integers, integer arrays and unions of such.
unsafe impl Zeroable for v4l2_capability {}
// SAFETY: as above.
unsafe impl Zeroable for v4l2_fmtdesc {}
// SAFETY: as above (the union's members are integer structs and a raw
// pointer, for which null is valid).
unsafe impl Zeroable for v4l2_format {}
// SAFETY: as above.
unsafe impl Zeroable for v4l2_streamparm {}
// SAFETY: as above.
unsafe impl Zeroable for v4l2_requestbuffers {}
// SAFETY: as above (the `m` union holds integers and raw pointers).
unsafe impl Zeroable for v4l2_buffer {}

/// A zero-initialised V4L2 struct. Only [`Zeroable`] types, so
/// `zeroed::<&u8>()` does not compile.
fn zeroed<T: Zeroable>() -> T {
    // SAFETY: `Zeroable` promises all-zero bytes are a valid `T`.
    unsafe { std::mem::zeroed() }
}

fn c_string(bytes: &[u8]) -> String {
    let end = bytes.iter().position(|&b| b == 0).unwrap_or(bytes.len());
    String::from_utf8_lossy(&bytes[..end]).into_owned()
}

/// What `VIDIOC_QUERYCAP` says about the device node.
#[derive(Debug, Clone)]
pub(crate) struct Capabilities {
    pub driver: String,
    pub card: String,
    /// The capabilities of this node (not of the whole physical device).
    pub device_caps: u32,
}

/// The format a driver settled on.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct PixFormat {
    pub width: u32,
    pub height: u32,
    pub fourcc: u32,
    pub bytes_per_line: u32,
}

/// A buffer the driver has filled, and the right to read it: the driver
/// does not write a buffer while it is dequeued, so the data borrowed
/// through [`BufferRing::data`] is stable until the token goes back with
/// [`BufferRing::queue`], which takes it by value. Not `Copy` or `Clone`,
/// so a buffer cannot be queued twice or read after it was queued.
#[derive(Debug)]
#[must_use = "a dequeued buffer must be queued again, or the ring loses it"]
pub(crate) struct Dequeued {
    index: usize,
    pub bytes_used: usize,
    pub flags: u32,
    /// The driver's `CLOCK_MONOTONIC` stamp, when it gives one.
    pub monotonic: Option<Duration>,
    pub sequence: u32,
}

impl Dequeued {
    /// A token for a scripted buffer source in tests.
    #[cfg(test)]
    pub(crate) fn scripted(
        index: usize,
        bytes_used: usize,
        flags: u32,
        monotonic: Option<Duration>,
        sequence: u32,
    ) -> Dequeued {
        Dequeued {
            index,
            bytes_used,
            flags,
            monotonic,
            sequence,
        }
    }

    /// Which buffer of the ring this is.
    #[cfg(test)]
    pub(crate) fn index(&self) -> usize {
        self.index
    }
}

/// An open V4L2 device node.
#[derive(Debug)]
pub(crate) struct Device {
    // std opens with O_CLOEXEC; O_NONBLOCK makes DQBUF return EAGAIN instead
    // of sleeping, so only poll() waits, and it waits with a timeout.
    file: File,
}

impl Device {
    pub fn open(path: &str) -> io::Result<Device> {
        let file = OpenOptions::new()
            .read(true)
            .write(true)
            .custom_flags(libc::O_NONBLOCK)
            .open(path)?;
        Ok(Device { file })
    }

    fn fd(&self) -> c_int {
        self.file.as_raw_fd()
    }

    pub fn query_caps(&self) -> io::Result<Capabilities> {
        let mut caps: v4l2_capability = zeroed();
        // SAFETY: QUERYCAP takes a v4l2_capability.
        unsafe { xioctl(self.fd(), vidioc::VIDIOC_QUERYCAP, &mut caps)? };
        let device_caps = if caps.capabilities & v4l::v4l_sys::V4L2_CAP_DEVICE_CAPS != 0 {
            caps.device_caps
        } else {
            caps.capabilities
        };
        Ok(Capabilities {
            driver: c_string(&caps.driver),
            card: c_string(&caps.card),
            device_caps,
        })
    }

    /// The fourcc codes the device can capture.
    pub fn pixel_formats(&self) -> io::Result<Vec<u32>> {
        let mut formats = Vec::new();
        for index in 0..MAX_FORMATS {
            let mut desc: v4l2_fmtdesc = zeroed();
            desc.index = index;
            desc.type_ = CAPTURE;
            // SAFETY: ENUM_FMT takes a v4l2_fmtdesc.
            match unsafe { xioctl(self.fd(), vidioc::VIDIOC_ENUM_FMT, &mut desc) } {
                Ok(()) => formats.push(desc.pixelformat),
                // EINVAL marks the end of the list.
                Err(e) if e.raw_os_error() == Some(libc::EINVAL) => break,
                Err(e) => return Err(e),
            }
        }
        Ok(formats)
    }

    /// `VIDIOC_S_FMT`; the driver may adjust every field, so the result is
    /// what it chose.
    pub fn set_format(&self, width: u32, height: u32, fourcc: u32) -> io::Result<PixFormat> {
        let mut format: v4l2_format = zeroed();
        format.type_ = CAPTURE;
        // `pix` is the union member the capture type uses.
        format.fmt.pix.width = width;
        format.fmt.pix.height = height;
        format.fmt.pix.pixelformat = fourcc;
        format.fmt.pix.field = v4l2_field_V4L2_FIELD_NONE;
        // SAFETY: S_FMT takes a v4l2_format.
        unsafe { xioctl(self.fd(), vidioc::VIDIOC_S_FMT, &mut format)? };
        // SAFETY: for a capture buffer type the kernel filled `pix`.
        let pix = unsafe { format.fmt.pix };
        Ok(PixFormat {
            width: pix.width,
            height: pix.height,
            fourcc: pix.pixelformat,
            bytes_per_line: pix.bytesperline,
        })
    }

    /// Asks for a frame interval of `numerator / denominator` seconds and
    /// returns the interval the driver chose; `None` when the driver has no
    /// frame-rate control.
    pub fn set_frame_interval(
        &self,
        numerator: u32,
        denominator: u32,
    ) -> io::Result<Option<(u32, u32)>> {
        let mut parm: v4l2_streamparm = zeroed();
        parm.type_ = CAPTURE;
        // SAFETY: G_PARM takes a v4l2_streamparm.
        match unsafe { xioctl(self.fd(), vidioc::VIDIOC_G_PARM, &mut parm) } {
            Ok(()) => {}
            Err(e) if matches!(e.raw_os_error(), Some(libc::EINVAL) | Some(libc::ENOTTY)) => {
                return Ok(None);
            }
            Err(e) => return Err(e),
        }
        // SAFETY: for a capture buffer type the kernel filled `capture`.
        let capture = unsafe { &mut parm.parm.capture };
        if capture.capability & v4l::v4l_sys::V4L2_CAP_TIMEPERFRAME == 0 {
            return Ok(None);
        }
        capture.timeperframe.numerator = numerator;
        capture.timeperframe.denominator = denominator;
        // SAFETY: S_PARM takes a v4l2_streamparm.
        unsafe { xioctl(self.fd(), vidioc::VIDIOC_S_PARM, &mut parm)? };
        // SAFETY: as above.
        let interval = unsafe { parm.parm.capture.timeperframe };
        Ok((interval.numerator != 0 && interval.denominator != 0)
            .then_some((interval.numerator, interval.denominator)))
    }

    /// Waits until a filled buffer can be dequeued, at most `timeout`.
    /// Returns false when nothing became ready (timeout or signal). An error or hang-up condition counts as
    /// ready: the following DQBUF reports what happened.
    pub fn wait_readable(&self, timeout: Duration) -> io::Result<bool> {
        let mut pfd = libc::pollfd {
            fd: self.fd(),
            events: libc::POLLIN,
            revents: 0,
        };
        // Round up: a sub-millisecond rest must not become a busy poll(0).
        let ms = c_int::try_from(timeout.as_micros().div_ceil(1000)).unwrap_or(c_int::MAX);
        // SAFETY: one valid pollfd, count 1.
        let n = unsafe { libc::poll(&mut pfd, 1, ms) };
        if n >= 0 {
            return Ok(n > 0);
        }
        let e = io::Error::last_os_error();
        // A signal: report "not ready"; the caller's deadline loop retries
        // with the time left.
        if e.kind() == io::ErrorKind::Interrupted {
            Ok(false)
        } else {
            Err(e)
        }
    }
}

/// One mmap'ed driver buffer.
#[derive(Debug)]
struct Mapping {
    ptr: NonNull<u8>,
    len: usize,
}

// SAFETY: the mapping is plain memory owned by this value; nothing else in
// the process aliases it, so moving it to another thread is sound.
unsafe impl Send for Mapping {}

impl Drop for Mapping {
    fn drop(&mut self) {
        // SAFETY: `ptr`/`len` came from a successful mmap and are unmapped once.
        // A failure leaves a stale mapping we cannot do anything about.
        let _ = unsafe { v4l2::munmap(self.ptr.as_ptr().cast(), self.len) };
    }
}

/// The ring of mmap buffers shared with the driver while streaming.
#[derive(Debug)]
pub(crate) struct BufferRing {
    maps: Vec<Mapping>,
    streaming: bool,
}

impl BufferRing {
    /// Allocates `count` buffers (the driver may grant a different number),
    /// maps them, queues them all and starts streaming.
    pub fn start(device: &Device, count: u32) -> io::Result<BufferRing> {
        let mut req: v4l2_requestbuffers = zeroed();
        req.count = count;
        req.type_ = CAPTURE;
        req.memory = MMAP;
        // SAFETY: REQBUFS takes a v4l2_requestbuffers.
        unsafe { xioctl(device.fd(), vidioc::VIDIOC_REQBUFS, &mut req)? };
        if req.count == 0 {
            return Err(io::Error::other("the driver granted no capture buffers"));
        }
        let mut ring = BufferRing {
            maps: Vec::with_capacity(req.count as usize),
            streaming: false,
        };
        // From here an early return drops `ring`, which unmaps and frees.
        for index in 0..req.count {
            let mut buf = buffer_desc(index);
            // SAFETY: QUERYBUF takes a v4l2_buffer.
            unsafe { xioctl(device.fd(), vidioc::VIDIOC_QUERYBUF, &mut buf)? };
            let len = buf.length as usize;
            // SAFETY: mapping the buffer at the offset the driver gave us; a
            // fresh shared mapping aliases no Rust memory. For MMAP buffers
            // the union holds `offset`.
            let ptr = unsafe {
                v4l2::mmap(
                    std::ptr::null_mut(),
                    len,
                    libc::PROT_READ | libc::PROT_WRITE,
                    libc::MAP_SHARED,
                    device.fd(),
                    buf.m.offset as libc::off_t,
                )?
            };
            let ptr = NonNull::new(ptr.cast::<u8>())
                .ok_or_else(|| io::Error::other("mmap returned null"))?;
            ring.maps.push(Mapping { ptr, len });
        }
        for index in 0..ring.maps.len() {
            // Fresh buffers: never dequeued, so no token exists for them.
            ring.queue_index(device, index)?;
        }
        let mut buf_type = CAPTURE as c_int;
        // SAFETY: STREAMON takes an int holding the buffer type.
        unsafe { xioctl(device.fd(), vidioc::VIDIOC_STREAMON, &mut buf_type)? };
        ring.streaming = true;
        Ok(ring)
    }

    pub fn len(&self) -> usize {
        self.maps.len()
    }

    /// Hands a dequeued buffer back to the driver; the token is used up, so
    /// no borrow of its data can outlive this.
    pub fn queue(&self, device: &Device, buf: Dequeued) -> io::Result<()> {
        self.queue_index(device, buf.index)
    }

    fn queue_index(&self, device: &Device, index: usize) -> io::Result<()> {
        let mut buf = buffer_desc(index as u32);
        // SAFETY: QBUF takes a v4l2_buffer.
        unsafe { xioctl(device.fd(), vidioc::VIDIOC_QBUF, &mut buf) }
    }

    /// Takes a filled buffer from the driver; `None` if none is ready yet.
    pub fn dequeue(&self, device: &Device) -> io::Result<Option<Dequeued>> {
        let mut buf = buffer_desc(0);
        // SAFETY: DQBUF takes a v4l2_buffer.
        match unsafe { xioctl(device.fd(), vidioc::VIDIOC_DQBUF, &mut buf) } {
            Ok(()) => {}
            Err(e) if e.kind() == io::ErrorKind::WouldBlock => return Ok(None),
            Err(e) => return Err(e),
        }
        let index = buf.index as usize;
        let Some(map) = self.maps.get(index) else {
            return Err(io::Error::other(format!(
                "driver returned unknown buffer index {index}"
            )));
        };
        let monotonic = (buf.flags & V4L2_BUF_FLAG_TIMESTAMP_MASK
            == V4L2_BUF_FLAG_TIMESTAMP_MONOTONIC)
            .then(|| {
                let micros = u64::try_from(buf.timestamp.tv_usec).unwrap_or(0);
                u64::try_from(buf.timestamp.tv_sec)
                    .ok()
                    .map(|s| Duration::from_secs(s) + Duration::from_micros(micros))
            })
            .flatten()
            .filter(|d| !d.is_zero());
        Ok(Some(Dequeued {
            index,
            bytes_used: (buf.bytesused as usize).min(map.len),
            flags: buf.flags,
            monotonic,
            sequence: buf.sequence,
        }))
    }

    /// The filled part of a dequeued buffer, borrowed for as long as the
    /// token is.
    pub fn data<'a>(&'a self, buf: &'a Dequeued) -> &'a [u8] {
        let map = &self.maps[buf.index];
        // SAFETY: the mapping is `len` bytes and `bytes_used <= len` (clamped
        // in dequeue). The driver does not write a buffer while it is
        // dequeued; it stays dequeued while the token lives, and this borrow
        // ends before `queue` can take the token.
        unsafe { std::slice::from_raw_parts(map.ptr.as_ptr(), buf.bytes_used) }
    }

    /// Stops streaming; the driver drops all queued buffers. The buffers are
    /// unmapped and freed when the ring is dropped.
    pub fn stop(&mut self, device: &Device) -> io::Result<()> {
        if !self.streaming {
            return Ok(());
        }
        self.streaming = false;
        let mut buf_type = CAPTURE as c_int;
        // SAFETY: STREAMOFF takes an int holding the buffer type.
        unsafe { xioctl(device.fd(), vidioc::VIDIOC_STREAMOFF, &mut buf_type) }
    }

    /// Stops streaming, unmaps the buffers and asks the driver to free them.
    pub fn release(mut self, device: &Device) -> io::Result<()> {
        let stopped = self.stop(device);
        self.maps.clear();
        let mut req: v4l2_requestbuffers = zeroed();
        req.type_ = CAPTURE;
        req.memory = MMAP;
        // SAFETY: REQBUFS takes a v4l2_requestbuffers; count 0 frees.
        let freed = unsafe { xioctl(device.fd(), vidioc::VIDIOC_REQBUFS, &mut req) };
        stopped.and(freed)
    }
}

fn buffer_desc(index: u32) -> v4l2_buffer {
    let mut buf: v4l2_buffer = zeroed();
    buf.index = index;
    buf.type_ = CAPTURE;
    buf.memory = MMAP;
    buf
}
