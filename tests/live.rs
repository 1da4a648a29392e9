//! The live view (`--live`): a WebSocket client speaking Foxglove's protocol connects to the
//! server while demonstrations run and receives the channel advertisements, the robot's URDF and
//! the egocentric point cloud; recordings stay byte-identical with a client subscribed; without
//! the `live` feature the view says how to get it.

use idp3::live::{LiveError, LiveView};

#[cfg(not(feature = "live"))]
#[test]
fn without_the_feature_the_live_view_says_how_to_build_it() {
    let e = LiveView::start("127.0.0.1:0", String::new()).unwrap_err();
    assert!(matches!(e, LiveError::NotBuilt), "{e:?}");
    assert!(e.to_string().contains("--features live"), "{e}");
}

#[test]
fn an_address_that_is_not_ip_and_port_is_refused_by_name() {
    for bad in ["localhost:8765", "127.0.0.1", "127.0.0.1:http"] {
        let e = LiveView::start(bad, String::new()).unwrap_err();
        assert!(matches!(e, LiveError::Address { .. }), "{bad}: {e:?}");
        assert!(e.to_string().contains(bad), "{e}");
    }
}

/// The panels of a layout tree (`{"first": ..., "second": ...}` down to panel ids).
fn panels(node: &serde_json::Value, out: &mut Vec<String>) {
    match node {
        serde_json::Value::String(id) => out.push(id.clone()),
        n => {
            panels(&n["first"], out);
            panels(&n["second"], out);
        }
    }
}

#[test]
fn the_foxglove_layout_shows_only_what_the_harness_publishes() {
    use idp3::live::{PARAM_ROBOT_DESCRIPTION, TOPIC_ROBOT_TF};
    use idp3::record::encode::Topic;
    use idp3::robot::layout::{ACTION_CHANNELS, STATE_CHANNELS};

    let file = concat!(env!("CARGO_MANIFEST_DIR"), "/tools/foxglove-layout.json");
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(file).unwrap()).unwrap();
    let published: Vec<&str> = Topic::ALL
        .iter()
        .map(|t| t.name())
        .chain([TOPIC_ROBOT_TF])
        .collect();
    let config = v["configById"].as_object().unwrap();
    let mut ids = Vec::new();
    panels(&v["layout"], &mut ids);
    ids.sort();
    let mut configured: Vec<String> = config.keys().cloned().collect();
    configured.sort();
    assert_eq!(ids, configured, "every panel placed and configured");

    let three_d = &config["3D!idp3"];
    for topic in three_d["topics"].as_object().unwrap().keys() {
        assert!(published.contains(&topic.as_str()), "3D panel: {topic}");
    }
    assert_eq!(three_d["topics"]["/camera/ego/points"]["visible"], true);
    let urdf = &three_d["layers"]["robot"];
    assert_eq!(urdf["layerId"], "foxglove.Urdf");
    assert_eq!(urdf["parameter"], PARAM_ROBOT_DESCRIPTION);
    assert_eq!(
        config["Image!idp3"]["imageMode"]["imageTopic"],
        Topic::Rgb.name()
    );
    assert!(published.contains(&config["RawMessages!events"]["topicPath"].as_str().unwrap()));

    // Plot paths name a joint of the channel they read: `TOPIC.joints[:]{name=="J"}.position`.
    let paths = config["Plot!targets"]["paths"].as_array().unwrap();
    assert!(!paths.is_empty());
    for p in paths {
        let value = p["value"].as_str().unwrap();
        let (topic, rest) = value.split_once(".joints[:]{name==\"").unwrap();
        let joint = rest.strip_suffix("\"}.position").unwrap();
        let names: &[&str] = match topic {
            t if t == Topic::JointStates.name() => &STATE_CHANNELS,
            t if t == Topic::Action.name() => &ACTION_CHANNELS,
            t => panic!("plot of {t}"),
        };
        assert!(
            names.contains(&joint),
            "{value}: no joint {joint} on {topic}"
        );
    }
}

#[cfg(feature = "live")]
mod with_the_feature {
    use std::net::TcpStream;
    use std::path::{Path, PathBuf};
    use std::sync::atomic::{AtomicBool, Ordering};
    use std::sync::Arc;
    use std::time::{Duration, Instant};

    use idp3::demos::{generate, DemoConfig};
    use idp3::live::{LiveView, PARAM_ROBOT_DESCRIPTION, TOPIC_ROBOT_TF};
    use idp3::record::foxglove::{FrameTransforms, JointStates, Message, PointCloud, RawImage};
    use idp3::robot::model::DEFAULT_URDF;
    use idp3::scene::Scene;
    use idp3::sensor::View;
    use idp3::sim::task::TaskKind;
    use serde_json::{json, Value};
    use tungstenite::client::IntoClientRequest;
    use tungstenite::stream::MaybeTlsStream;
    use tungstenite::{Message as WsMessage, WebSocket};

    const POINTS: usize = 2000;

    fn temp(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("idp3-live-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        d
    }

    fn config() -> DemoConfig {
        DemoConfig {
            rounds: 1,
            max_seconds: 40.0,
            points: POINTS,
            ..DemoConfig::default()
        }
    }

    fn demo(out: &Path, live: Option<&Arc<LiveView>>) -> PathBuf {
        let s = generate(
            &Scene::lab(),
            "lab",
            TaskKind::PickPlace,
            View::Ego,
            1,
            5,
            &config(),
            out,
            live,
            |_, _| {},
        )
        .unwrap();
        s.files[0].clone()
    }

    fn connect(port: u16) -> WebSocket<MaybeTlsStream<TcpStream>> {
        let mut request = format!("ws://127.0.0.1:{port}")
            .into_client_request()
            .unwrap();
        request
            .headers_mut()
            .insert("sec-websocket-protocol", "foxglove.sdk.v1".parse().unwrap());
        let (mut ws, response) = tungstenite::connect(request).unwrap();
        assert_eq!(
            response.headers()["sec-websocket-protocol"],
            "foxglove.sdk.v1"
        );
        if let MaybeTlsStream::Plain(s) = ws.get_mut() {
            s.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
        }
        ws
    }

    fn send(ws: &mut WebSocket<MaybeTlsStream<TcpStream>>, v: Value) {
        ws.send(WsMessage::text(v.to_string())).unwrap();
    }

    /// What a client saw: the advertised channels, the server's capabilities, the URDF
    /// parameter (when asked for) and the first message of each subscribed topic.
    struct Seen {
        channels: Vec<Value>,
        capabilities: Vec<Value>,
        urdf: Option<Value>,
        messages: std::collections::HashMap<String, Vec<u8>>,
    }

    /// Connects, subscribes to `topics` once they are advertised (and asks for the robot
    /// description if `urdf`), and reads until a message of each has come. `running` says
    /// whether the run that produces the data is still going (a panic in it fails the test at
    /// once instead of at the deadline).
    fn listen(port: u16, topics: &[&str], urdf: bool, running: &dyn Fn() -> bool) -> Seen {
        let mut ws = connect(port);
        let mut seen = Seen {
            channels: Vec::new(),
            capabilities: Vec::new(),
            urdf: None,
            messages: Default::default(),
        };
        let mut subscribed = false;
        let deadline = Instant::now() + Duration::from_secs(300);
        while seen.messages.len() < topics.len() || (urdf && seen.urdf.is_none()) {
            assert!(
                Instant::now() < deadline,
                "timed out; advertised {:?}",
                seen.channels
            );
            assert!(running(), "the run ended before the client had its data");
            let msg = match ws.read() {
                Ok(m) => m,
                Err(tungstenite::Error::Io(e))
                    if matches!(
                        e.kind(),
                        std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                    ) =>
                {
                    continue
                }
                Err(e) => panic!("{e}"),
            };
            match msg {
                WsMessage::Text(text) => {
                    let v: Value = serde_json::from_str(&text).unwrap();
                    match v["op"].as_str() {
                        Some("serverInfo") => {
                            seen.capabilities = v["capabilities"].as_array().unwrap().clone()
                        }
                        Some("advertise") => seen
                            .channels
                            .extend(v["channels"].as_array().unwrap().iter().cloned()),
                        Some("parameterValues") => seen.urdf = Some(v["parameters"].clone()),
                        _ => {}
                    }
                }
                WsMessage::Binary(data) => {
                    assert_eq!(data[0], 1, "message data");
                    let subscription = u32::from_le_bytes(data[1..5].try_into().unwrap());
                    let topic = topics[subscription as usize];
                    seen.messages
                        .entry(topic.to_string())
                        .or_insert_with(|| data[13..].to_vec());
                }
                _ => {}
            }
            let ids: Option<Vec<Value>> = topics
                .iter()
                .map(|t| {
                    seen.channels
                        .iter()
                        .find(|c| c["topic"] == *t)
                        .map(|c| c["id"].clone())
                })
                .collect();
            if let (false, Some(ids)) = (subscribed, ids) {
                let subscriptions: Vec<Value> = ids
                    .iter()
                    .enumerate()
                    .map(|(i, id)| json!({"id": i, "channelId": id}))
                    .collect();
                send(
                    &mut ws,
                    json!({"op": "subscribe", "subscriptions": subscriptions}),
                );
                if urdf {
                    send(
                        &mut ws,
                        json!({"op": "getParameters",
                               "parameterNames": [PARAM_ROBOT_DESCRIPTION], "id": "urdf"}),
                    );
                }
                subscribed = true;
            }
        }
        seen
    }

    #[test]
    fn a_client_sees_the_channels_the_robot_and_the_cloud_and_recordings_do_not_change() {
        let view = Arc::new(LiveView::start("127.0.0.1:0", DEFAULT_URDF.to_string()).unwrap());
        assert!(!view.wants_frames(), "no client yet");

        // Demonstrations with the same seed, one after another, until the client has its data.
        let root = temp("demos");
        let stop = Arc::new(AtomicBool::new(false));
        let producer = {
            let (view, stop, root) = (view.clone(), stop.clone(), root.clone());
            std::thread::spawn(move || {
                let mut files = Vec::new();
                while !stop.load(Ordering::Relaxed) {
                    files.push(demo(&root.join(files.len().to_string()), Some(&view)));
                }
                files
            })
        };

        // Every channel an egocentric demonstration sends.
        let got = listen(
            view.port(),
            &[
                "/idp3/tick",
                "/joint_states",
                "/action/joint_targets",
                "/tf",
                "/camera/ego/points",
                "/camera/rgb",
                "/task/events",
                TOPIC_ROBOT_TF,
            ],
            true,
            &|| !producer.is_finished(),
        );
        let (channels, capabilities) = (&got.channels, &got.capabilities);
        let urdf = got.urdf.clone();
        let cloud = PointCloud::decode(&*got.messages["/camera/ego/points"]).unwrap();
        let tf = FrameTransforms::decode(&*got.messages[TOPIC_ROBOT_TF]).unwrap();
        let tick: Value = serde_json::from_slice(&got.messages["/idp3/tick"]).unwrap();
        assert!(
            tick["tick"].is_u64() && tick["time_bits"].is_string(),
            "{tick}"
        );
        let event: Value = serde_json::from_slice(&got.messages["/task/events"]).unwrap();
        assert!(event.is_object(), "{event}");
        let rgb = RawImage::decode(&*got.messages["/camera/rgb"]).unwrap();
        assert_eq!(
            (rgb.width, rgb.height, rgb.encoding.as_str()),
            (224, 224, "rgb8")
        );
        assert_eq!(rgb.data.len(), 224 * 224 * 3);
        let state = JointStates::decode(&*got.messages["/joint_states"]).unwrap();
        assert_eq!(state.joints.len(), 32);
        stop.store(true, Ordering::Relaxed);

        // Every channel a recording has is advertised with its encoding and schema, and the
        // robot's frames besides.
        let advertised = |topic: &str| channels.iter().find(|c| c["topic"] == topic).cloned();
        for (topic, encoding, schema) in [
            ("/idp3/tick", "json", "idp3.Tick"),
            ("/joint_states", "protobuf", "foxglove.JointStates"),
            ("/action/joint_targets", "protobuf", "foxglove.JointStates"),
            ("/tf", "protobuf", "foxglove.FrameTransforms"),
            ("/camera/ego/points", "protobuf", "foxglove.PointCloud"),
            ("/camera/third/points", "protobuf", "foxglove.PointCloud"),
            ("/world/points", "protobuf", "foxglove.PointCloud"),
            ("/camera/rgb", "protobuf", "foxglove.RawImage"),
            ("/task/events", "json", "idp3.TaskEvent"),
            (TOPIC_ROBOT_TF, "protobuf", "foxglove.FrameTransforms"),
        ] {
            let c = advertised(topic).unwrap_or_else(|| panic!("{topic} not advertised"));
            assert_eq!(c["encoding"], encoding, "{topic}");
            assert_eq!(c["schemaName"], schema, "{topic}");
        }
        assert!(
            capabilities.iter().any(|c| c == "parameters"),
            "{capabilities:?}"
        );

        // The URDF as the parameter Foxglove's URDF layer reads.
        let urdf = urdf.unwrap();
        assert_eq!(urdf[0]["name"], PARAM_ROBOT_DESCRIPTION);
        assert_eq!(urdf[0]["value"], DEFAULT_URDF);

        // The egocentric cloud as recorded: its frame, xyz floats and byte colours, every point.
        assert_eq!(cloud.frame_id, "head_camera_optical_frame");
        assert_eq!(cloud.fields.len(), 6);
        assert_eq!(cloud.point_stride, idp3::record::encode::POINT_STRIDE_RGB8);
        assert_eq!(cloud.data.len(), POINTS * 16);

        // The robot's links as its URDF's tree: one parent per frame, the hands' fingers below
        // the hand base the recording's /tf places.
        let model = idp3::robot::RobotModel::default_gr1().unwrap();
        let mut children: Vec<&str> = tf
            .transforms
            .iter()
            .map(|t| t.child_frame_id.as_str())
            .collect();
        children.sort_unstable();
        let n = children.len();
        children.dedup();
        assert_eq!(children.len(), n, "a frame with two parents");
        assert!(
            n + 4 >= model.links.len() - 1,
            "{n} of {} links",
            model.links.len()
        );
        let hand = model.link_id("L_hand_base_link").unwrap();
        let finger = model.links[hand].child_joints[0];
        let finger = &model.links[model.joints[finger].child].name;
        assert!(
            tf.transforms
                .iter()
                .any(|t| &t.child_frame_id == finger && t.parent_frame_id == "L_hand_base_link"),
            "{finger} not below L_hand_base_link"
        );
        assert!(!children.contains(&"L_hand_base_link"), "placed by /tf");

        // The recordings made while the client listened are the recordings made without it.
        let files = producer.join().unwrap();
        let reference_dir = temp("reference");
        let reference = std::fs::read(demo(&reference_dir, None)).unwrap();
        for f in &files {
            assert!(
                std::fs::read(f).unwrap() == reference,
                "{} differs from the recording made without a live view",
                f.display()
            );
        }
        let _ = std::fs::remove_dir_all(&root);
        let _ = std::fs::remove_dir_all(&reference_dir);
    }

    #[test]
    fn a_client_that_subscribes_to_nothing_wants_no_frames() {
        let view = LiveView::start("127.0.0.1:0", String::new()).unwrap();
        let mut ws = connect(view.port());
        let t = Instant::now();
        while view.client_count() == 0 && t.elapsed() < Duration::from_secs(10) {
            std::thread::sleep(Duration::from_millis(10));
        }
        assert_eq!(view.client_count(), 1);
        // Read the server's greeting; nothing is subscribed, so no frame is wanted.
        let _ = ws.read();
        assert!(!view.wants_frames());
        assert!(!view.wants_robot_frames());
    }

    #[test]
    fn sim_streams_the_joints_by_name_and_the_robots_frames() {
        let view = Arc::new(LiveView::start("127.0.0.1:0", DEFAULT_URDF.to_string()).unwrap());
        let stop = Arc::new(AtomicBool::new(false));
        let producer = {
            let (view, stop) = (view.clone(), stop.clone());
            std::thread::spawn(move || {
                while !stop.load(Ordering::Relaxed) {
                    idp3::bench::sim::reaching_run(
                        &Scene::lab(),
                        idp3::robot::RobotModel::default_gr1().unwrap(),
                        idp3::sim::SimConfig::default(),
                        0,
                        1.0,
                        Some(&view),
                        |_, _| {},
                    )
                    .unwrap();
                }
            })
        };
        let got = listen(
            view.port(),
            &["/joint_states", "/action/joint_targets", TOPIC_ROBOT_TF],
            false,
            &|| !producer.is_finished(),
        );
        stop.store(true, Ordering::Relaxed);
        producer.join().unwrap();
        let state = JointStates::decode(&*got.messages["/joint_states"]).unwrap();
        let target = JointStates::decode(&*got.messages["/action/joint_targets"]).unwrap();
        let model = idp3::robot::RobotModel::default_gr1().unwrap();
        for m in [&state, &target] {
            assert!(m.joints.len() >= 14, "{} joints", m.joints.len());
            for j in &m.joints {
                assert!(model.joint_id(&j.name).is_some(), "no joint {}", j.name);
                assert!(j.position.is_some_and(f64::is_finite), "{}", j.name);
            }
        }
        let tf = FrameTransforms::decode(&*got.messages[TOPIC_ROBOT_TF]).unwrap();
        assert!(
            tf.transforms.len() > 20,
            "{} link frames",
            tf.transforms.len()
        );
    }
}
