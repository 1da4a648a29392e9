//! The RealSense L515 on the real robot, feeding the same point-cloud pipeline as the simulator.
//!
//! Path chosen: a small Python helper process (`realsense_helper.py`, embedded in the binary)
//! that streams frames over a pipe. The L515 needs librealsense 2.54.2 (support was removed in
//! 2.55.1); Debian has no librealsense package and `realsense-rust` links a system library that a
//! robot PC would have to build from source with the right version, while
//! `pip install pyrealsense2==2.54.2.5684` carries that exact library inside its wheel. The pipe
//! costs one copy of a 640x480 frame (0.6 MB) per frame, nothing at 30 Hz.
//!
//! Stream format (one record per frame, little-endian): the magic `RSF1`, a u32 header length,
//! a JSON header `{width, height, fx, fy, cx, cy, depth_scale, has_color}`, `width * height` u16
//! depth units (0 = no return), then `width * height * 3` RGB bytes when `has_color`. The
//! codec is always compiled (tests write a recorded stream and decode it into clouds); spawning
//! the helper needs the `realsense` feature.
//!
//! A reader thread keeps only the newest frame and when it arrived, so a stalled camera shows up
//! as an old frame to the watchdog instead of blocking the control tick.

use std::io::{Read, Write};
use std::sync::{Arc, Mutex};
use std::time::Instant;

use rapier3d::math::Pose;
use serde::{Deserialize, Serialize};

use super::decorators::StreamingCamera;
use super::HalError;
use crate::sensor::{DepthFrame, Intrinsics};

pub const MAGIC: [u8; 4] = *b"RSF1";
/// The L515's fixed depth unit (m).
pub const L515_DEPTH_SCALE: f32 = 0.00025;
/// The helper script, written next to a temp file at start-up.
pub const HELPER_SCRIPT: &str = include_str!("helper.py");
/// The install line printed when pyrealsense2 is missing.
pub const INSTALL_HINT: &str =
    "pip install pyrealsense2==2.54.2.5684 (the last librealsense with L515 support)";

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum CameraError {
    #[error("frame stream: {0}")]
    Stream(String),
    #[error("frame stream ended")]
    Ended,
    #[error("no L515 found (devices: {found})")]
    NoL515 { found: String },
    #[error("realsense helper: {0}")]
    Helper(String),
}

/// The JSON header of one frame.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FrameHeader {
    pub width: u32,
    pub height: u32,
    pub fx: f32,
    pub fy: f32,
    pub cx: f32,
    pub cy: f32,
    pub depth_scale: f32,
    pub has_color: bool,
}

/// One decoded frame in device units.
#[derive(Clone, Debug, PartialEq)]
pub struct RawFrame {
    pub header: FrameHeader,
    pub depth: Vec<u16>,
    pub color: Option<Vec<[u8; 3]>>,
}

impl FrameHeader {
    /// The depth intrinsics the frame was streamed with.
    pub fn intrinsics(&self) -> Intrinsics {
        Intrinsics {
            width: self.width,
            height: self.height,
            fx: self.fx,
            fy: self.fy,
            cx: self.cx,
            cy: self.cy,
        }
    }
}

impl RawFrame {
    /// From a frame in metres (a simulated one, for recordings and tests): depth quantised to
    /// `depth_scale` units as the L515 does.
    pub fn from_depth_frame(f: &DepthFrame, depth_scale: f32) -> Self {
        let i = f.intrinsics;
        Self {
            header: FrameHeader {
                width: i.width,
                height: i.height,
                fx: i.fx,
                fy: i.fy,
                cx: i.cx,
                cy: i.cy,
                depth_scale,
                has_color: !f.color.is_empty(),
            },
            depth: f
                .depth
                .iter()
                .map(|z| (z / depth_scale).round().clamp(0.0, u16::MAX as f32) as u16)
                .collect(),
            color: (!f.color.is_empty()).then(|| f.color.clone()),
        }
    }

    /// The frame in the pipeline's form: depth in metres, colour at depth resolution, no labels.
    pub fn to_depth_frame(&self, stamp: f64) -> DepthFrame {
        let h = &self.header;
        let n = (h.width * h.height) as usize;
        DepthFrame {
            intrinsics: h.intrinsics(),
            depth: self
                .depth
                .iter()
                .map(|d| *d as f32 * h.depth_scale)
                .collect(),
            color: self.color.clone().unwrap_or_else(|| vec![[0, 0, 0]; n]),
            label: vec![crate::sensor::render::NO_HIT; n],
            labels: Vec::new(),
            pose: Pose::IDENTITY,
            stamp,
        }
    }
}

/// Writes one frame record.
pub fn write_frame(out: &mut impl Write, f: &RawFrame) -> std::io::Result<()> {
    let header = serde_json::to_vec(&f.header)?;
    out.write_all(&MAGIC)?;
    out.write_all(&(header.len() as u32).to_le_bytes())?;
    out.write_all(&header)?;
    let depth: Vec<u8> = f.depth.iter().flat_map(|d| d.to_le_bytes()).collect();
    out.write_all(&depth)?;
    if let Some(c) = &f.color {
        let rgb: Vec<u8> = c.iter().flatten().copied().collect();
        out.write_all(&rgb)?;
    }
    Ok(())
}

fn read_exact_or(input: &mut impl Read, buf: &mut [u8], what: &str) -> Result<(), CameraError> {
    input
        .read_exact(buf)
        .map_err(|e| CameraError::Stream(format!("{what}: {e}")))
}

/// Reads the next frame record; `Err(Ended)` at a clean end of stream.
pub fn read_frame(input: &mut impl Read) -> Result<RawFrame, CameraError> {
    let mut magic = [0u8; 4];
    let mut got = 0;
    while got < 4 {
        match input.read(&mut magic[got..]) {
            Ok(0) if got == 0 => return Err(CameraError::Ended),
            Ok(0) => return Err(CameraError::Stream("stream ends inside a magic".into())),
            Ok(n) => got += n,
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
            Err(e) => return Err(CameraError::Stream(e.to_string())),
        }
    }
    if magic != MAGIC {
        return Err(CameraError::Stream(format!(
            "bytes 0-3 are {magic:02x?}, not the frame magic \"RSF1\""
        )));
    }
    let mut len = [0u8; 4];
    read_exact_or(input, &mut len, "header length")?;
    let len = u32::from_le_bytes(len) as usize;
    if len > 4096 {
        return Err(CameraError::Stream(format!(
            "header length {len} is implausible (at most 4096)"
        )));
    }
    let mut header = vec![0u8; len];
    read_exact_or(input, &mut header, "header")?;
    let header: FrameHeader =
        serde_json::from_slice(&header).map_err(|e| CameraError::Stream(format!("header: {e}")))?;
    let intr = Intrinsics {
        width: header.width,
        height: header.height,
        fx: header.fx,
        fy: header.fy,
        cx: header.cx,
        cy: header.cy,
    };
    intr.validate()
        .map_err(|e| CameraError::Stream(format!("header: {e}")))?;
    if header.width > 4096 || header.height > 4096 {
        return Err(CameraError::Stream(format!(
            "header: {}x{} is larger than any L515 mode",
            header.width, header.height
        )));
    }
    if !(header.depth_scale > 0.0 && header.depth_scale.is_finite()) {
        return Err(CameraError::Stream(format!(
            "header: depth_scale {} must be positive",
            header.depth_scale
        )));
    }
    let n = (header.width * header.height) as usize;
    let mut depth = vec![0u8; n * 2];
    read_exact_or(input, &mut depth, "depth")?;
    let depth = depth
        .chunks_exact(2)
        .map(|c| u16::from_le_bytes([c[0], c[1]]))
        .collect();
    let color = if header.has_color {
        let mut rgb = vec![0u8; n * 3];
        read_exact_or(input, &mut rgb, "color")?;
        Some(rgb.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect())
    } else {
        None
    };
    Ok(RawFrame {
        header,
        depth,
        color,
    })
}

/// A device as the helper's `--list` reports it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RsDevice {
    pub name: String,
    pub serial: String,
    #[serde(default)]
    pub product_line: String,
    #[serde(default)]
    pub firmware: String,
}

#[derive(Deserialize)]
struct Discovery {
    ok: bool,
    #[serde(default)]
    devices: Vec<RsDevice>,
    #[serde(default)]
    error: String,
}

/// Parses the helper's `--list` output and picks the L515 (the one with `serial`, if given).
pub fn pick_l515(listing: &str, serial: Option<&str>) -> Result<RsDevice, CameraError> {
    let d: Discovery = serde_json::from_str(listing.trim())
        .map_err(|e| CameraError::Helper(format!("unreadable device list: {e}")))?;
    if !d.ok {
        return Err(CameraError::Helper(d.error));
    }
    let found = if d.devices.is_empty() {
        "none".to_string()
    } else {
        d.devices
            .iter()
            .map(|x| format!("{} #{}", x.name, x.serial))
            .collect::<Vec<_>>()
            .join(", ")
    };
    d.devices
        .into_iter()
        .find(|x| x.name.contains("L515") && serial.is_none_or(|s| s == x.serial))
        .ok_or(CameraError::NoL515 { found })
}

/// The newest frame of a stream, filled by a reader thread.
pub struct StreamCamera {
    pub name: String,
    latest: Arc<Mutex<Slot>>,
    reader: Option<std::thread::JoinHandle<()>>,
    child: Option<std::process::Child>,
}

#[derive(Default)]
struct Slot {
    frame: Option<(RawFrame, Instant)>,
    end: Option<CameraError>,
    frames: u64,
}

impl StreamCamera {
    /// Starts reading frames from `input` on a thread.
    pub fn from_reader(name: &str, mut input: impl Read + Send + 'static) -> Self {
        let latest: Arc<Mutex<Slot>> = Arc::default();
        let slot = latest.clone();
        let reader = std::thread::spawn(move || loop {
            let r = read_frame(&mut input);
            let Ok(mut s) = slot.lock() else { return };
            match r {
                Ok(f) => {
                    s.frame = Some((f, Instant::now()));
                    s.frames += 1;
                }
                Err(e) => {
                    s.end = Some(e);
                    return;
                }
            }
        });
        Self {
            name: name.into(),
            latest,
            reader: Some(reader),
            child: None,
        }
    }

    /// Waits until the stream has ended (recorded streams in tests).
    pub fn join_reader(&mut self) {
        if let Some(r) = self.reader.take() {
            let _ = r.join();
        }
    }

    /// Frames received so far.
    pub fn frames(&self) -> u64 {
        self.latest.lock().map(|s| s.frames).unwrap_or(0)
    }

    /// Waits up to `timeout` for the first frame and returns its header (the intrinsics the
    /// camera streams), so a run can check its camera before anything moves.
    pub fn first_header(&self, timeout: std::time::Duration) -> Result<FrameHeader, CameraError> {
        let start = Instant::now();
        loop {
            {
                // The header only: a polled frame is not copied.
                let s = self
                    .latest
                    .lock()
                    .map_err(|_| CameraError::Stream("reader thread panicked".into()))?;
                match (&s.frame, &s.end) {
                    (Some((f, _)), _) => return Ok(f.header.clone()),
                    (None, Some(e)) => {
                        return Err(CameraError::Stream(format!("no frame before: {e}")))
                    }
                    (None, None) if start.elapsed() >= timeout => {
                        return Err(CameraError::Stream(format!(
                            "no frame within {:.1} s",
                            timeout.as_secs_f64()
                        )))
                    }
                    (None, None) => {}
                }
            }
            std::thread::sleep(std::time::Duration::from_millis(5));
        }
    }

    /// The newest frame and its age (s). A stream that ended is an error only once no frame was
    /// ever received; otherwise the last frame keeps ageing and the watchdog decides.
    pub fn latest(&self) -> Result<(RawFrame, f64), CameraError> {
        let s = self
            .latest
            .lock()
            .map_err(|_| CameraError::Stream("reader thread panicked".into()))?;
        match (&s.frame, &s.end) {
            (Some((f, at)), _) => Ok((f.clone(), at.elapsed().as_secs_f64())),
            (None, Some(e)) => Err(CameraError::Stream(format!("no frame before: {e}"))),
            (None, None) => Err(CameraError::Stream("no frame yet".into())),
        }
    }
}

impl Drop for StreamCamera {
    fn drop(&mut self) {
        if let Some(c) = &mut self.child {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

/// Configuration of the L515 path.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RealSenseConfig {
    /// The Python interpreter that has pyrealsense2 installed.
    pub python: String,
    /// Pick this serial number when several cameras are connected.
    pub serial: Option<String>,
    pub width: u32,
    pub height: u32,
    pub fps: u32,
    /// Seconds to wait for the first frame, whose intrinsics are checked against the policy's
    /// camera before the robot moves.
    pub first_frame_timeout: f64,
}

impl Default for RealSenseConfig {
    fn default() -> Self {
        Self {
            python: "python3".into(),
            serial: None,
            width: 640,
            height: 480,
            fps: 30,
            first_frame_timeout: 3.0,
        }
    }
}

/// Lists devices through the helper and picks the L515.
#[cfg(feature = "realsense")]
pub fn discover(config: &RealSenseConfig) -> Result<RsDevice, CameraError> {
    let script = helper_path()?;
    let out = std::process::Command::new(&config.python)
        .arg(&script)
        .arg("--list")
        .output()
        .map_err(|e| CameraError::Helper(format!("cannot run {}: {e}", config.python)))?;
    pick_l515(
        &String::from_utf8_lossy(&out.stdout),
        config.serial.as_deref(),
    )
}

#[cfg(feature = "realsense")]
fn helper_path() -> Result<std::path::PathBuf, CameraError> {
    let p = std::env::temp_dir().join(format!("idp3-realsense-helper-{}.py", std::process::id()));
    std::fs::write(&p, HELPER_SCRIPT)
        .map_err(|e| CameraError::Helper(format!("cannot write {}: {e}", p.display())))?;
    Ok(p)
}

/// Starts streaming from the L515 through the helper process.
#[cfg(feature = "realsense")]
pub fn open_l515(name: &str, config: &RealSenseConfig) -> Result<StreamCamera, HalError> {
    let cam = |e: CameraError| HalError::Backend {
        backend: "l515".into(),
        message: e.to_string(),
    };
    let device = discover(config).map_err(cam)?;
    let script = helper_path().map_err(cam)?;
    let mut child = std::process::Command::new(&config.python)
        .arg(&script)
        .args(["--serial", &device.serial])
        .args(["--width", &config.width.to_string()])
        .args(["--height", &config.height.to_string()])
        .args(["--fps", &config.fps.to_string()])
        .stdout(std::process::Stdio::piped())
        .spawn()
        .map_err(|e| cam(CameraError::Helper(format!("cannot start: {e}"))))?;
    let stdout = child
        .stdout
        .take()
        .ok_or_else(|| cam(CameraError::Helper("no stdout pipe".into())))?;
    let mut c = StreamCamera::from_reader(name, stdout);
    c.child = Some(child);
    Ok(c)
}

#[cfg(not(feature = "realsense"))]
pub fn open_l515(_name: &str, _config: &RealSenseConfig) -> Result<StreamCamera, HalError> {
    Err(HalError::FeatureMissing {
        feature: "realsense",
        what: "the RealSense L515 camera",
    })
}

impl StreamingCamera for StreamCamera {
    fn name(&self) -> &str {
        &self.name
    }

    fn latest_frame(&mut self, now: f64) -> Result<DepthFrame, String> {
        let (f, age) = self.latest().map_err(|e| e.to_string())?;
        Ok(f.to_depth_frame(now - age))
    }
}
