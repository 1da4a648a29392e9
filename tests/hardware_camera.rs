//! The L515 path without a camera: a recorded frame stream (written here from simulated frames)
//! decodes into exactly the clouds the simulator pipeline makes from the same quantised depth;
//! the stream reader keeps the newest frame; device discovery answers "no L515 found" cleanly,
//! and the embedded helper run under a Python without pyrealsense2 says how to install it.

use std::io::Cursor;

use idp3::deploy::{self, DeployConfig};
use idp3::hardware::decorators::WithCamera;
use idp3::hardware::realsense::{
    self, pick_l515, read_frame, CameraError, RawFrame, StreamCamera, L515_DEPTH_SCALE,
};
use idp3::hardware::{Clock, DepthCamera};
use idp3::sensor::pointcloud::egocentric_cloud;
use idp3::util::rng::Rng;

#[test]
fn a_recorded_stream_decodes_into_the_simulator_clouds() {
    let cfg = DeployConfig::embedded().unwrap();
    let mut sim = deploy::sim_backend(&cfg).unwrap();
    let frames: Vec<_> = (0..3)
        .map(|_| {
            let f = sim.capture("ego").unwrap();
            sim.wait_until(sim.now() + 0.1).unwrap();
            f
        })
        .collect();
    let mut stream = Vec::new();
    for f in &frames {
        realsense::write_frame(
            &mut stream,
            &RawFrame::from_depth_frame(f, L515_DEPTH_SCALE),
        )
        .unwrap();
    }
    let mut input = Cursor::new(stream.clone());
    for f in &frames {
        let raw = read_frame(&mut input).unwrap();
        let decoded = raw.to_depth_frame(f.stamp);
        assert_eq!(decoded.intrinsics, f.intrinsics);
        assert_eq!(decoded.color, f.color);
        // The device's quantisation: within half a unit of the rendered depth.
        for (a, b) in decoded.depth.iter().zip(&f.depth) {
            assert!((a - b).abs() <= L515_DEPTH_SCALE * 0.5 + 1e-6, "{a} vs {b}");
        }
        // The same pipeline on the same depth gives the same cloud, point for point.
        let quantised: Vec<f32> = f
            .depth
            .iter()
            .map(|z| (z / L515_DEPTH_SCALE).round() * L515_DEPTH_SCALE)
            .collect();
        let n = 1024;
        let from_stream = egocentric_cloud(
            &decoded.depth,
            Some(decoded.color.as_slice()),
            &decoded.intrinsics,
            n,
            &mut Rng::new(7),
        );
        let from_sim = egocentric_cloud(
            &quantised,
            Some(f.color.as_slice()),
            &f.intrinsics,
            n,
            &mut Rng::new(7),
        );
        assert_eq!(from_stream.len(), n);
        assert_eq!(from_stream, from_sim);
        assert!(from_stream.iter().any(|p| p[2] > 0.1), "an empty cloud");
    }
    assert_eq!(read_frame(&mut input), Err(CameraError::Ended));

    // Through the reader thread and the camera combinator: the newest frame, stamped on the
    // body's clock.
    let mut cam = StreamCamera::from_reader("ego", Cursor::new(stream));
    cam.join_reader();
    assert_eq!(cam.frames(), 3);
    let mut with = WithCamera {
        inner: sim,
        camera: cam,
    };
    let f = with.capture("ego").unwrap();
    assert!(f.stamp <= with.now());
    assert!(
        (f.depth[1000] - frames[2].depth[1000]).abs() <= L515_DEPTH_SCALE * 0.5 + 1e-6,
        "not the newest frame"
    );
    assert!(with.capture("third").is_err());
}

#[test]
fn corrupt_streams_are_named() {
    assert!(matches!(
        read_frame(&mut Cursor::new(b"XXXX\0\0\0\0".to_vec())),
        Err(CameraError::Stream(m)) if m.contains("not the frame magic")
    ));
    let mut s = Vec::new();
    let raw = RawFrame {
        header: realsense::FrameHeader {
            width: 4,
            height: 2,
            fx: 3.0,
            fy: 3.0,
            cx: 2.0,
            cy: 1.0,
            depth_scale: L515_DEPTH_SCALE,
            has_color: true,
        },
        depth: vec![4000; 8],
        color: Some(vec![[1, 2, 3]; 8]),
    };
    realsense::write_frame(&mut s, &raw).unwrap();
    assert_eq!(read_frame(&mut Cursor::new(s.clone())).unwrap(), raw);
    s.truncate(s.len() - 5);
    assert!(matches!(
        read_frame(&mut Cursor::new(s)),
        Err(CameraError::Stream(m)) if m.starts_with("color")
    ));
}

/// Deployment reads the L515's first frame before anything moves and refuses intrinsics that
/// are not the camera the policy was trained through; a stream that ends before its first frame
/// is an error, not a wait forever.
#[test]
fn the_first_frame_decides_whether_the_camera_is_the_trained_one() {
    use idp3::sensor::{CameraSpec, Intrinsics, L515Mode};
    use std::time::Duration;
    // A calibrated L515 at 640 x 480 (within a percent of the nominal field of view).
    let calibrated = Intrinsics {
        width: 640,
        height: 480,
        fx: 460.2,
        fy: 460.4,
        cx: 322.6,
        cy: 244.9,
    };
    let raw = RawFrame {
        header: realsense::FrameHeader {
            width: calibrated.width,
            height: calibrated.height,
            fx: calibrated.fx,
            fy: calibrated.fy,
            cx: calibrated.cx,
            cy: calibrated.cy,
            depth_scale: L515_DEPTH_SCALE,
            has_color: false,
        },
        depth: vec![2000; calibrated.pixels()],
        color: None,
    };
    let mut s = Vec::new();
    realsense::write_frame(&mut s, &raw).unwrap();
    let camera = StreamCamera::from_reader("ego", Cursor::new(s));
    let header = camera.first_header(Duration::from_secs(5)).unwrap();
    assert_eq!(header.intrinsics(), calibrated);
    let live = CameraSpec::with_intrinsics(header.intrinsics());
    let tolerance = idp3::sensor::camera::INTRINSICS_TOLERANCE;
    let vga = CameraSpec::simulated(L515Mode::Vga);
    CameraSpec::check(Some(&vga), &live, "the first frame", tolerance).unwrap();
    let qvga = CameraSpec::simulated(L515Mode::Qvga);
    let err = CameraSpec::check(Some(&qvga), &live, "the first frame", tolerance)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("320x240") && err.contains("640x480") && err.contains("first frame"),
        "{err}"
    );
    let silent = StreamCamera::from_reader("ego", Cursor::new(Vec::new()));
    let err = silent.first_header(Duration::from_secs(5)).unwrap_err();
    assert!(err.to_string().contains("no frame"), "{err}");
}

#[test]
fn discovery_without_an_l515() {
    let e = pick_l515(r#"{"ok": true, "devices": []}"#, None).unwrap_err();
    assert_eq!(e.to_string(), "no L515 found (devices: none)");
    let d435 = r#"{"ok": true, "devices": [{"name": "Intel RealSense D435", "serial": "123"}]}"#;
    assert_eq!(
        pick_l515(d435, None).unwrap_err().to_string(),
        "no L515 found (devices: Intel RealSense D435 #123)"
    );
    let two = r#"{"ok": true, "devices": [
        {"name": "Intel RealSense L515", "serial": "f001"},
        {"name": "Intel RealSense L515", "serial": "f002"}]}"#;
    assert_eq!(pick_l515(two, None).unwrap().serial, "f001");
    assert_eq!(pick_l515(two, Some("f002")).unwrap().serial, "f002");
    assert!(matches!(
        pick_l515(two, Some("f003")),
        Err(CameraError::NoL515 { .. })
    ));
    assert!(matches!(
        pick_l515(r#"{"ok": false, "error": "boom"}"#, None),
        Err(CameraError::Helper(m)) if m == "boom"
    ));
}

/// The embedded helper, run for real: where pyrealsense2 is missing it says how to install it;
/// where it is installed but no camera is plugged in, discovery says "no L515 found".
#[test]
fn the_helper_answers_cleanly_without_a_camera() {
    let script = std::env::temp_dir().join(format!("idp3-rs-helper-{}.py", std::process::id()));
    std::fs::write(&script, realsense::HELPER_SCRIPT).unwrap();
    let out = match std::process::Command::new("python3")
        .arg(&script)
        .arg("--list")
        .output()
    {
        Ok(o) => o,
        Err(_) => {
            eprintln!("skipped: python3 is not available");
            return;
        }
    };
    let text = String::from_utf8_lossy(&out.stdout);
    match pick_l515(&text, None) {
        Err(CameraError::Helper(m)) => {
            assert!(m.contains("pip install pyrealsense2==2.54.2.5684"), "{m}")
        }
        Err(CameraError::NoL515 { .. }) => {}
        other => panic!("unexpected discovery result {other:?} from {text}"),
    }
}

#[cfg(not(feature = "realsense"))]
#[test]
fn the_l515_without_the_feature_names_it() {
    let e = realsense::open_l515("ego", &Default::default())
        .err()
        .unwrap();
    assert!(e.to_string().contains("--features realsense"), "{e}");
}
