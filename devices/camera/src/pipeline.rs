//! GStreamer sources: the way NVIDIA supports CSI cameras on a Jetson (`nvarguscamerasrc`,
//! whose sensors give raw Bayer under V4L2), USB cameras through GStreamer's own decoders,
//! and a test pattern for bring-up without a camera. The pipeline ends in an appsink that
//! keeps one buffer, the newest, in BGRx at the configured size.

use std::path::Path;

/// The presets a `pipeline` setting may name instead of a whole pipeline.
pub const PRESETS: [&str; 3] = ["csi", "usb", "test"];

/// What a camera's frames are asked for at, as GStreamer caps fields.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Request {
    pub width: u32,
    pub height: u32,
    pub fps: f64,
}

impl Request {
    /// `width=W,height=H,framerate=N/D`.
    fn caps(&self) -> String {
        let (n, d) = fraction(self.fps);
        format!(
            "width={},height={},framerate={n}/{d}",
            self.width, self.height
        )
    }
}

/// `fps` as a fraction GStreamer reads (thousandths at most: 29.97 is 29970/1000).
fn fraction(fps: f64) -> (u64, u64) {
    let thousandths = (fps * 1000.0).round() as u64;
    let g = gcd(thousandths, 1000);
    (thousandths / g, 1000 / g)
}

fn gcd(a: u64, b: u64) -> u64 {
    if b == 0 { a.max(1) } else { gcd(b, a % b) }
}

/// The pipeline that `spec` names: a preset (`csi` with the sensor `sensor_id`, `usb` on
/// `device`, `test`), or `spec` itself, which must end in an appsink. The appsink's caps
/// and queue are set when the pipeline is opened, so a preset ends in a bare `appsink`.
pub fn describe(spec: &str, device: &Path, sensor_id: u32, at: Request) -> Result<String, String> {
    let caps = at.caps();
    let bgrx = "video/x-raw,format=BGRx";
    Ok(match spec.trim() {
        "csi" => format!(
            "nvarguscamerasrc sensor-id={sensor_id} ! video/x-raw(memory:NVMM),{caps} ! \
             nvvidconv ! {bgrx} ! appsink name=fastrlap"
        ),
        "usb" => format!(
            "v4l2src device=\"{}\" ! image/jpeg,{caps} ! jpegdec ! videoconvert ! {bgrx} ! \
             appsink name=fastrlap",
            device.display()
        ),
        "test" => format!(
            "videotestsrc is-live=true pattern=ball ! video/x-raw,{caps} ! videoconvert ! \
             {bgrx} ! appsink name=fastrlap"
        ),
        "" => {
            return Err(format!(
                "is empty: name a preset ({}) or give a pipeline ending in an appsink",
                PRESETS.join(", ")
            ));
        }
        own => {
            let last = own
                .rsplit('!')
                .next()
                .unwrap_or("")
                .split_whitespace()
                .next();
            if last != Some("appsink") {
                return Err(format!(
                    "{own:?} neither names a preset ({}) nor ends in an appsink",
                    PRESETS.join(", ")
                ));
            }
            own.to_string()
        }
    })
}

#[cfg(feature = "gstreamer")]
pub use capture::GstCamera;

#[cfg(feature = "gstreamer")]
mod capture {
    use std::time::Duration;

    use gstreamer as gst;
    use gstreamer::prelude::*;
    use gstreamer_app::AppSink;
    use gstreamer_video::{VideoCapsBuilder, VideoFormat, VideoFrameRef, VideoInfo};

    use crate::CameraError;

    /// How long a pipeline has to deliver its first frame (Argus takes a second or two
    /// to start a sensor).
    const FIRST_FRAME_WITHIN: Duration = Duration::from_secs(5);

    /// A running pipeline whose appsink holds the newest frame only.
    pub struct GstCamera {
        pipeline: gst::Pipeline,
        sink: AppSink,
        bus: gst::Bus,
        /// The first frame, taken while opening, until a newer one is asked for.
        first: Option<gst::Sample>,
    }

    fn failed(element: &str, message: impl ToString) -> CameraError {
        CameraError::Pipeline {
            element: element.to_string(),
            message: message.to_string(),
        }
    }

    impl GstCamera {
        /// Builds and starts `description`, its appsink asked for `width` x `height`
        /// BGRx, and waits for the first frame.
        pub fn open(description: &str, width: u32, height: u32) -> Result<GstCamera, CameraError> {
            gst::init().map_err(|e| failed("gstreamer", e))?;
            let pipeline =
                gst::parse::launch_full(description, None, gst::ParseFlags::FATAL_ERRORS)
                    .map_err(|e| {
                        // The csi preset on a machine without NVIDIA's plugins.
                        let hint = if description.starts_with("nvarguscamerasrc") {
                            " (nvarguscamerasrc is NVIDIA's: JetPack installs it)"
                        } else {
                            ""
                        };
                        failed("pipeline", format!("{e} (in {description:?}){hint}"))
                    })?
                    .downcast::<gst::Pipeline>()
                    .map_err(|_| {
                        failed(
                            "pipeline",
                            format!("{description:?} is one element, not a pipeline"),
                        )
                    })?;
            let sink = pipeline
                .iterate_sinks()
                .into_iter()
                .flatten()
                .find_map(|e| e.downcast::<AppSink>().ok())
                .ok_or_else(|| failed("pipeline", format!("{description:?} has no appsink")))?;
            // One buffer, the newest: an unbounded queue lags by as much as it holds.
            sink.set_drop(true);
            sink.set_max_buffers(1);
            sink.set_sync(false);
            sink.set_property("enable-last-sample", false);
            let width = i32::try_from(width).map_err(|_| failed("appsink", "width too large"))?;
            let height =
                i32::try_from(height).map_err(|_| failed("appsink", "height too large"))?;
            sink.set_caps(Some(
                &VideoCapsBuilder::new()
                    .format(VideoFormat::Bgrx)
                    .width(width)
                    .height(height)
                    .build(),
            ));
            // Stamps on CLOCK_MONOTONIC, the clock of every other stamp on the car.
            let clock = gst::SystemClock::obtain();
            clock.set_property("clock-type", gst::ClockType::Monotonic);
            pipeline.use_clock(Some(&clock));
            let bus = pipeline
                .bus()
                .ok_or_else(|| failed("pipeline", "has no bus"))?;
            let mut camera = GstCamera {
                pipeline,
                sink,
                bus,
                first: None,
            };
            if camera.pipeline.set_state(gst::State::Playing).is_err() {
                camera.check_bus()?;
                return Err(failed("pipeline", "refused to start"));
            }
            camera.first = Some(camera.pull(FIRST_FRAME_WITHIN)?);
            Ok(camera)
        }

        /// The caps the appsink negotiated, e.g. `video/x-raw, format=(string)BGRx, ...`.
        pub fn caps(&self) -> Option<String> {
            self.sink
                .static_pad("sink")
                .and_then(|p| p.current_caps())
                .map(|c| c.to_string())
        }

        /// An error or end of stream the pipeline reported, as an error.
        fn check_bus(&self) -> Result<(), CameraError> {
            let Some(message) = self
                .bus
                .pop_filtered(&[gst::MessageType::Error, gst::MessageType::Eos])
            else {
                return Ok(());
            };
            let element = message
                .src()
                .map_or_else(|| "pipeline".to_string(), |s| s.name().to_string());
            Err(match message.view() {
                gst::MessageView::Error(e) => match e.debug() {
                    Some(debug) => failed(&element, format!("{} ({debug})", e.error())),
                    None => failed(&element, e.error()),
                },
                _ => failed(&element, "end of stream"),
            })
        }

        fn pull(&self, within: Duration) -> Result<gst::Sample, CameraError> {
            self.check_bus()?;
            let timeout = gst::ClockTime::from_nseconds(within.as_nanos() as u64);
            match self.sink.try_pull_sample(timeout) {
                Some(sample) => Ok(sample),
                None => {
                    self.check_bus()?;
                    if self.sink.is_eos() {
                        Err(failed(&self.sink.name(), "end of stream"))
                    } else {
                        Err(CameraError::NoFrame(within))
                    }
                }
            }
        }

        /// Waits at most `within` for the newest frame and hands its BGRx rows, as they
        /// lie in the mapped buffer, to `read`; returns what `read` did and the frame's
        /// capture time on CLOCK_MONOTONIC (none where the buffer has no timestamp).
        pub fn newest<R>(
            &mut self,
            within: Duration,
            read: impl FnOnce(&[u8]) -> R,
        ) -> Result<(R, Option<u64>), CameraError> {
            let sample = match self.first.take() {
                Some(first) => match self.pull(Duration::ZERO) {
                    Ok(newer) => newer,
                    Err(CameraError::NoFrame(_)) => first,
                    Err(e) => return Err(e),
                },
                None => self.pull(within)?,
            };
            let bad = |m: &str| failed(&self.sink.name(), m);
            let buffer = sample
                .buffer()
                .ok_or_else(|| bad("a sample without a buffer"))?;
            let caps = sample.caps().ok_or_else(|| bad("a sample without caps"))?;
            let info = VideoInfo::from_caps(caps).map_err(|e| bad(&e.to_string()))?;
            let frame = VideoFrameRef::from_buffer_ref_readable(buffer, &info)
                .map_err(|e| bad(&e.to_string()))?;
            let rows = frame.plane_data(0).map_err(|e| bad(&e.to_string()))?;
            let captured = buffer.pts().and_then(|pts| {
                let segment = sample.segment()?.downcast_ref::<gst::ClockTime>()?;
                let running = segment.to_running_time(pts)?;
                Some((self.pipeline.base_time()? + running).nseconds())
            });
            Ok((read(rows), captured))
        }
    }

    impl Drop for GstCamera {
        fn drop(&mut self) {
            let _ = self.pipeline.set_state(gst::State::Null);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const AT: Request = Request {
        width: 1280,
        height: 720,
        fps: 30.0,
    };

    #[test]
    fn presets_name_their_source_size_and_rate() {
        let csi = describe("csi", Path::new("/dev/video0"), 1, AT).unwrap();
        assert!(csi.starts_with("nvarguscamerasrc sensor-id=1 ! video/x-raw(memory:NVMM),width=1280,height=720,framerate=30/1 ! nvvidconv"), "{csi}");
        let usb = describe("usb", Path::new("/dev/video2"), 0, AT).unwrap();
        assert!(
            usb.starts_with("v4l2src device=\"/dev/video2\" ! image/jpeg,width=1280"),
            "{usb}"
        );
        let test = describe(
            " test ",
            Path::new("/dev/video0"),
            0,
            Request { fps: 29.97, ..AT },
        )
        .unwrap();
        assert!(test.contains("framerate=2997/100"), "{test}");
        for p in [csi, usb, test] {
            assert!(
                p.ends_with("! video/x-raw,format=BGRx ! appsink name=fastrlap"),
                "{p}"
            );
        }
    }

    #[test]
    fn a_pipeline_of_ones_own_must_end_in_an_appsink() {
        let own = "videotestsrc ! videoconvert ! appsink name=x max-buffers=4";
        assert_eq!(describe(own, Path::new(""), 0, AT).unwrap(), own);
        for wrong in ["videotestsrc ! autovideosink", "", "cis"] {
            let e = describe(wrong, Path::new(""), 0, AT).unwrap_err();
            assert!(e.contains("csi, usb, test"), "{e}");
        }
    }

    #[cfg(feature = "gstreamer")]
    mod capture {
        use std::time::{Duration, Instant};

        use super::super::*;
        use crate::{CameraError, Converter, Crop, Format, SIZE};

        const SMALL: Request = Request {
            width: 320,
            height: 240,
            fps: 30.0,
        };

        fn now_ns() -> u64 {
            let t = nix::time::clock_gettime(nix::time::ClockId::CLOCK_MONOTONIC).unwrap();
            t.tv_sec() as u64 * 1_000_000_000 + t.tv_nsec() as u64
        }

        #[test]
        fn the_test_pattern_gives_the_newest_frame_stamped_on_the_monotonic_clock() {
            let test = describe("test", Path::new(""), 0, SMALL).unwrap();
            let mut camera = GstCamera::open(&test, 320, 240).unwrap();
            let caps = camera.caps().unwrap();
            assert!(
                caps.contains("BGRx") && caps.contains("320") && caps.contains("240"),
                "{caps}"
            );
            let mut converter =
                Converter::new(Format::Bgrx, 320, 240, Crop::centered_square(320, 240)).unwrap();
            let mut frame = vec![0u8; SIZE * SIZE * 3];
            for _ in 0..3 {
                // The pattern keeps running while nobody reads: what comes is what was
                // captured last, not the oldest of a queue.
                std::thread::sleep(Duration::from_millis(300));
                let (converted, captured) = camera
                    .newest(Duration::from_secs(5), |rows| {
                        converter.frame(rows, &mut frame)
                    })
                    .unwrap();
                converted.unwrap();
                let (captured, now) = (captured.expect("a stamped buffer"), now_ns());
                assert!(captured <= now, "captured {captured} after now {now}");
                assert!(
                    now - captured < 250_000_000,
                    "a frame {} ms old",
                    (now - captured) / 1_000_000
                );
            }
            let lit = frame.iter().filter(|&&v| v > 128).count();
            assert!(
                lit > 0 && lit < frame.len(),
                "a ball on black: {lit} bright bytes"
            );
        }

        #[test]
        fn broken_pipelines_name_their_element() {
            let e = GstCamera::open("nosuchsrc ! appsink", 320, 240)
                .err()
                .unwrap();
            assert!(e.to_string().contains("nosuchsrc"), "{e}");
            let missing = "filesrc location=/nonexistent/file ! decodebin ! videoconvert ! appsink";
            let e = GstCamera::open(missing, 320, 240).err().unwrap();
            assert!(
                matches!(&e, CameraError::Pipeline { element, .. } if element.starts_with("filesrc")),
                "{e}"
            );
        }

        #[test]
        fn the_end_of_the_stream_is_an_error() {
            let three = "videotestsrc num-buffers=3 ! video/x-raw,width=320,height=240 ! \
                         videoconvert ! appsink";
            let mut camera = GstCamera::open(three, 320, 240).unwrap();
            let until = Instant::now() + Duration::from_secs(30);
            let e = loop {
                match camera.newest(Duration::from_millis(200), |rows| rows.len()) {
                    Ok((n, _)) => assert_eq!(n, 320 * 240 * 4),
                    Err(e) => break e,
                }
                assert!(Instant::now() < until, "no end of stream");
            };
            assert!(e.to_string().contains("end of stream"), "{e}");
        }
    }
}
