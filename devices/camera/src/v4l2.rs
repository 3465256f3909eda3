//! V4L2 capture with memory-mapped buffers: the camera fills 2 to 4 buffers in turn; each
//! take dequeues every filled one, keeps the newest and gives the rest straight back, so a
//! frame is never one from a backlog. Frames carry the driver's CLOCK_MONOTONIC capture
//! time.
//!
//! There is no camera on the machine this was written on: the ioctl path is exercised only
//! as far as refusing a device that is not a camera. Everything after the buffer (decode,
//! crop, scale) is tested on recorded buffers.
// Unsafe: V4L2 is ioctls on C structs and buffers mmap'ed from the driver.
#![allow(unsafe_code)]

use std::fs::{File, OpenOptions};
use std::num::NonZeroUsize;
use std::os::fd::AsFd;
use std::os::unix::fs::OpenOptionsExt;
use std::path::{Path, PathBuf};
use std::ptr::NonNull;
use std::time::Duration;

use nix::errno::Errno;
use nix::poll::{PollFd, PollFlags, PollTimeout, poll};
use nix::sys::mman::{MapFlags, ProtFlags, mmap, munmap};

use crate::{CameraError, Format};

const BUF_TYPE_VIDEO_CAPTURE: u32 = 1;
const MEMORY_MMAP: u32 = 1;
const FIELD_NONE: u32 = 1;
const CAP_VIDEO_CAPTURE: u32 = 0x0000_0001;
const CAP_STREAMING: u32 = 0x0400_0000;
const BUF_FLAG_TIMESTAMP_MASK: u32 = 0xe000;
const BUF_FLAG_TIMESTAMP_MONOTONIC: u32 = 0x2000;
/// Buffers asked for: enough that the camera never waits, few enough that none grows old.
const BUFFERS: u32 = 3;

const fn fourcc(c: &[u8; 4]) -> u32 {
    c[0] as u32 | (c[1] as u32) << 8 | (c[2] as u32) << 16 | (c[3] as u32) << 24
}

#[repr(C)]
struct Capability {
    driver: [u8; 16],
    card: [u8; 32],
    bus_info: [u8; 32],
    version: u32,
    capabilities: u32,
    device_caps: u32,
    reserved: [u32; 3],
}

#[repr(C)]
#[derive(Clone, Copy)]
struct PixFormat {
    width: u32,
    height: u32,
    pixelformat: u32,
    field: u32,
    bytesperline: u32,
    sizeimage: u32,
    colorspace: u32,
    private: u32,
    flags: u32,
    ycbcr_enc: u32,
    quantization: u32,
    xfer_func: u32,
}

/// `struct v4l2_format`: the union holds pointers in other members, hence its alignment.
#[repr(C)]
union FormatUnion {
    pix: PixFormat,
    raw: [u8; 200],
    _align: [u64; 25],
}

#[repr(C)]
struct V4l2Format {
    kind: u32,
    fmt: FormatUnion,
}

#[repr(C)]
struct RequestBuffers {
    count: u32,
    kind: u32,
    memory: u32,
    capabilities: u32,
    flags: u8,
    reserved: [u8; 3],
}

#[repr(C)]
#[derive(Clone, Copy)]
struct Timeval {
    sec: i64,
    usec: i64,
}

#[repr(C)]
#[derive(Clone, Copy)]
struct Timecode {
    kind: u32,
    flags: u32,
    frames: u8,
    seconds: u8,
    minutes: u8,
    hours: u8,
    userbits: [u8; 4],
}

#[repr(C)]
#[derive(Clone, Copy)]
union BufferM {
    offset: u32,
    userptr: u64,
}

#[repr(C)]
#[derive(Clone, Copy)]
struct Buffer {
    index: u32,
    kind: u32,
    bytesused: u32,
    flags: u32,
    field: u32,
    timestamp: Timeval,
    timecode: Timecode,
    sequence: u32,
    memory: u32,
    m: BufferM,
    length: u32,
    reserved2: u32,
    request_fd: i32,
}

#[repr(C)]
#[derive(Clone, Copy)]
struct Fraction {
    numerator: u32,
    denominator: u32,
}

#[repr(C)]
#[derive(Clone, Copy)]
struct CaptureParm {
    capability: u32,
    capturemode: u32,
    timeperframe: Fraction,
    extendedmode: u32,
    readbuffers: u32,
    reserved: [u32; 4],
}

#[repr(C)]
union ParmUnion {
    capture: CaptureParm,
    raw: [u8; 200],
}

#[repr(C)]
struct StreamParm {
    kind: u32,
    parm: ParmUnion,
}

// The kernel's sizes on 64-bit Linux (x86-64 and the Jetson's aarch64): a layout mistake
// here would corrupt memory, so it stops the build instead.
#[cfg(target_pointer_width = "64")]
const _: () = {
    assert!(size_of::<Capability>() == 104);
    assert!(size_of::<V4l2Format>() == 208);
    assert!(size_of::<RequestBuffers>() == 20);
    assert!(size_of::<Buffer>() == 88);
    assert!(size_of::<StreamParm>() == 204);
};

nix::ioctl_read!(vidioc_querycap, b'V', 0, Capability);
nix::ioctl_readwrite!(vidioc_s_fmt, b'V', 5, V4l2Format);
nix::ioctl_readwrite!(vidioc_reqbufs, b'V', 8, RequestBuffers);
nix::ioctl_readwrite!(vidioc_querybuf, b'V', 9, Buffer);
nix::ioctl_readwrite!(vidioc_qbuf, b'V', 15, Buffer);
nix::ioctl_readwrite!(vidioc_dqbuf, b'V', 17, Buffer);
nix::ioctl_write_ptr!(vidioc_streamon, b'V', 18, i32);
nix::ioctl_write_ptr!(vidioc_streamoff, b'V', 19, i32);
nix::ioctl_readwrite!(vidioc_s_parm, b'V', 22, StreamParm);

struct Mapped {
    ptr: NonNull<std::ffi::c_void>,
    len: usize,
}

/// A streaming V4L2 camera.
pub struct V4l2Camera {
    file: File,
    path: PathBuf,
    buffers: Vec<Mapped>,
    /// The buffer held since the last take (given back on the next).
    held: Option<u32>,
    /// The frame rate the driver granted, where it has a rate control.
    fps: Option<f64>,
}

// SAFETY: the mapped buffers are owned by this value alone and only read through &mut self.
unsafe impl Send for V4l2Camera {}

fn zeroed<T>() -> T {
    // SAFETY: only used for the plain C structs above, for which all-zero is valid.
    unsafe { std::mem::zeroed() }
}

impl V4l2Camera {
    /// Opens `path`, sets `format` at `width` x `height` and `fps`, and starts streaming.
    pub fn open(
        path: &Path,
        format: Format,
        width: u32,
        height: u32,
        fps: f64,
    ) -> Result<V4l2Camera, CameraError> {
        let fail = |what: &str, e: Errno| CameraError::Device {
            path: path.to_path_buf(),
            message: format!("{what}: {}", e.desc()),
        };
        let file = OpenOptions::new()
            .read(true)
            .write(true)
            .custom_flags(nix::libc::O_NONBLOCK | nix::libc::O_CLOEXEC)
            .open(path)
            .map_err(|error| CameraError::Read {
                path: path.to_path_buf(),
                error,
            })?;
        let fd = std::os::fd::AsRawFd::as_raw_fd(&file);
        let mut cap: Capability = zeroed();
        // SAFETY: fd is open; cap is a correctly sized v4l2_capability.
        unsafe { vidioc_querycap(fd, &mut cap) }
            .map_err(|e| fail("not a V4L2 device (VIDIOC_QUERYCAP)", e))?;
        let caps = if cap.device_caps != 0 {
            cap.device_caps
        } else {
            cap.capabilities
        };
        if caps & CAP_VIDEO_CAPTURE == 0 || caps & CAP_STREAMING == 0 {
            return Err(CameraError::Device {
                path: path.to_path_buf(),
                message: "not a streaming video capture device".into(),
            });
        }
        let pixelformat = match format {
            Format::Mjpeg => fourcc(b"MJPG"),
            Format::Yuyv => fourcc(b"YUYV"),
            // V4L2_PIX_FMT_XBGR32: bytes B, G, R, unused.
            Format::Bgrx => fourcc(b"XR24"),
        };
        let mut f: V4l2Format = zeroed();
        f.kind = BUF_TYPE_VIDEO_CAPTURE;
        f.fmt.pix = PixFormat {
            width,
            height,
            pixelformat,
            field: FIELD_NONE,
            bytesperline: 0,
            sizeimage: 0,
            colorspace: 0,
            private: 0,
            flags: 0,
            ycbcr_enc: 0,
            quantization: 0,
            xfer_func: 0,
        };
        // SAFETY: fd is open; f is a correctly sized v4l2_format.
        unsafe { vidioc_s_fmt(fd, &mut f) }.map_err(|e| fail("VIDIOC_S_FMT", e))?;
        // SAFETY: the driver filled the pix member for a capture type.
        let got = unsafe { f.fmt.pix };
        if (got.width, got.height, got.pixelformat) != (width, height, pixelformat) {
            return Err(CameraError::Device {
                path: path.to_path_buf(),
                message: format!(
                    "the camera offers {}x{} {:?} for the {width}x{height} {format:?} asked for: \
                     set [cars.NAME.camera] to a mode it has",
                    got.width,
                    got.height,
                    got.pixelformat.to_le_bytes().map(char::from)
                ),
            });
        }
        let mut parm: StreamParm = zeroed();
        parm.kind = BUF_TYPE_VIDEO_CAPTURE;
        parm.parm.capture = CaptureParm {
            timeperframe: Fraction {
                numerator: 1000,
                denominator: (fps * 1000.0).round() as u32,
            },
            ..zeroed()
        };
        // SAFETY: fd is open; parm is a correctly sized v4l2_streamparm. Some cameras have
        // no frame rate control: their own rate is kept.
        let granted = match unsafe { vidioc_s_parm(fd, &mut parm) } {
            Err(e) => {
                tracing::warn!(device = %path.display(), "the camera's frame rate cannot be set ({}); keeping its own", e.desc());
                None
            }
            Ok(_) => {
                // SAFETY: a capture stream's parameters are the `capture` member.
                let t = unsafe { parm.parm.capture.timeperframe };
                (t.numerator > 0).then(|| f64::from(t.denominator) / f64::from(t.numerator))
            }
        };
        if let Some(granted) = granted.filter(|g| (g - fps).abs() > 0.01 * fps) {
            tracing::warn!(device = %path.display(), "the camera runs at {granted:.2} frames/s, not the {fps} asked (the nearest it has)");
        }
        let mut req = RequestBuffers {
            count: BUFFERS,
            kind: BUF_TYPE_VIDEO_CAPTURE,
            memory: MEMORY_MMAP,
            ..zeroed()
        };
        // SAFETY: fd is open; req is a correctly sized v4l2_requestbuffers.
        unsafe { vidioc_reqbufs(fd, &mut req) }.map_err(|e| fail("VIDIOC_REQBUFS", e))?;
        if !(2..=4).contains(&req.count) {
            return Err(CameraError::Device {
                path: path.to_path_buf(),
                message: format!("the driver gave {} buffers, 2 to 4 are needed", req.count),
            });
        }
        let mut camera = V4l2Camera {
            file,
            path: path.to_path_buf(),
            buffers: Vec::new(),
            held: None,
            fps: granted,
        };
        for index in 0..req.count {
            let mut b = camera.buffer(index);
            // SAFETY: fd is open; b is a correctly sized v4l2_buffer.
            unsafe { vidioc_querybuf(fd, &mut b) }.map_err(|e| fail("VIDIOC_QUERYBUF", e))?;
            let len = NonZeroUsize::new(b.length as usize).ok_or_else(|| CameraError::Device {
                path: path.to_path_buf(),
                message: "a buffer of 0 bytes".into(),
            })?;
            // SAFETY: maps the driver's buffer at the offset it gave; unmapped in Drop.
            let ptr = unsafe {
                mmap(
                    None,
                    len,
                    ProtFlags::PROT_READ,
                    MapFlags::MAP_SHARED,
                    camera.file.as_fd(),
                    // SAFETY: for MMAP buffers the driver sets the offset member.
                    i64::from(b.m.offset),
                )
            }
            .map_err(|e| fail("mmap", e))?;
            camera.buffers.push(Mapped {
                ptr,
                len: len.get(),
            });
            // SAFETY: as above.
            unsafe { vidioc_qbuf(fd, &mut b) }.map_err(|e| fail("VIDIOC_QBUF", e))?;
        }
        let kind = BUF_TYPE_VIDEO_CAPTURE as i32;
        // SAFETY: fd is open; kind is the buffer type.
        unsafe { vidioc_streamon(fd, &kind) }.map_err(|e| fail("VIDIOC_STREAMON", e))?;
        Ok(camera)
    }

    fn buffer(&self, index: u32) -> Buffer {
        Buffer {
            index,
            kind: BUF_TYPE_VIDEO_CAPTURE,
            memory: MEMORY_MMAP,
            ..zeroed()
        }
    }

    fn fd(&self) -> i32 {
        std::os::fd::AsRawFd::as_raw_fd(&self.file)
    }

    fn requeue(&mut self, index: u32) -> Result<(), CameraError> {
        let mut b = self.buffer(index);
        // SAFETY: fd is open; b names a buffer this camera dequeued.
        unsafe { vidioc_qbuf(self.fd(), &mut b) }.map_err(|e| CameraError::Device {
            path: self.path.clone(),
            message: format!("VIDIOC_QBUF: {}", e.desc()),
        })?;
        Ok(())
    }

    /// The frame rate the driver granted (None: it has no rate control).
    pub fn fps(&self) -> Option<f64> {
        self.fps
    }

    /// The newest frame, waiting up to `timeout` for one: its bytes and its capture time
    /// on CLOCK_MONOTONIC, ns (None if the driver stamps another clock).
    pub fn newest(&mut self, timeout: Duration) -> Result<(&[u8], Option<u64>), CameraError> {
        if let Some(index) = self.held.take() {
            self.requeue(index)?;
        }
        let mut newest: Option<Buffer> = None;
        loop {
            let mut b = self.buffer(0);
            // SAFETY: fd is open; b is a correctly sized v4l2_buffer.
            match unsafe { vidioc_dqbuf(self.fd(), &mut b) } {
                Ok(_) => {
                    if let Some(older) = newest.replace(b) {
                        self.requeue(older.index)?;
                    }
                }
                Err(Errno::EAGAIN) if newest.is_some() => break,
                Err(Errno::EAGAIN) => {
                    let ms = u16::try_from(timeout.as_millis()).unwrap_or(u16::MAX);
                    let mut fds = [PollFd::new(self.file.as_fd(), PollFlags::POLLIN)];
                    match poll(&mut fds, PollTimeout::from(ms)) {
                        Ok(0) => {
                            return Err(CameraError::Device {
                                path: self.path.clone(),
                                message: format!("no frame within {timeout:?}"),
                            });
                        }
                        Ok(_) | Err(Errno::EINTR) => {}
                        Err(e) => {
                            return Err(CameraError::Device {
                                path: self.path.clone(),
                                message: format!("poll: {}", e.desc()),
                            });
                        }
                    }
                }
                Err(Errno::EINTR) => {}
                Err(e) => {
                    return Err(CameraError::Device {
                        path: self.path.clone(),
                        message: format!("VIDIOC_DQBUF: {}", e.desc()),
                    });
                }
            }
        }
        let Some(b) = newest else {
            unreachable!("the loop ends only with a buffer");
        };
        let mapped = self
            .buffers
            .get(b.index as usize)
            .ok_or_else(|| CameraError::Device {
                path: self.path.clone(),
                message: format!(
                    "the driver returned buffer {} of {}",
                    b.index,
                    self.buffers.len()
                ),
            })?;
        self.held = Some(b.index);
        let used = (b.bytesused as usize).min(mapped.len);
        // SAFETY: the buffer is mapped for `len` bytes and the driver does not write it
        // while it is dequeued (until the next take queues it again).
        let bytes = unsafe { std::slice::from_raw_parts(mapped.ptr.as_ptr().cast::<u8>(), used) };
        let monotonic = b.flags & BUF_FLAG_TIMESTAMP_MASK == BUF_FLAG_TIMESTAMP_MONOTONIC;
        let ns = monotonic
            .then(|| b.timestamp.sec as u64 * 1_000_000_000 + b.timestamp.usec as u64 * 1000);
        Ok((bytes, ns))
    }
}

impl Drop for V4l2Camera {
    fn drop(&mut self) {
        let kind = BUF_TYPE_VIDEO_CAPTURE as i32;
        // SAFETY: fd is open; stopping a stream that is on is always allowed.
        let _ = unsafe { vidioc_streamoff(self.fd(), &kind) };
        for m in self.buffers.drain(..) {
            // SAFETY: each was mapped by open() with this length and is not used after.
            let _ = unsafe { munmap(m.ptr, m.len) };
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_file_that_is_not_a_camera_is_refused_by_name() {
        let e = V4l2Camera::open(Path::new("/dev/null"), Format::Mjpeg, 640, 480, 30.0)
            .err()
            .unwrap();
        let text = e.to_string();
        assert!(
            text.contains("/dev/null") && text.contains("not a V4L2 device"),
            "{text}"
        );
        let e = V4l2Camera::open(Path::new("/dev/video99"), Format::Yuyv, 640, 480, 30.0)
            .err()
            .unwrap();
        assert!(e.to_string().contains("/dev/video99"), "{e}");
    }

    #[test]
    fn fourcc_codes_are_the_kernels() {
        assert_eq!(fourcc(b"MJPG"), 0x4750_4a4d);
        assert_eq!(fourcc(b"YUYV"), 0x5659_5559);
    }
}
