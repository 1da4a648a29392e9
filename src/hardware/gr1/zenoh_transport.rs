//! The zenoh 0.11 transport to the Fourier robot server (feature `gr1`), and a stand-in server
//! speaking the same topics for loopback tests and for trying a deployment without a robot.
//!
//! Client settings as fourier-grx-client's: peer mode, `connect = tcp/<ip>:7447`, multicast and
//! gossip scouting off; commands go out with congestion control DROP and priority REAL_TIME.
//! zenoh reconnects silently, so a lost link shows up as joint state that stops arriving, which
//! the watchdog turns into hold, then disable.

use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use ::zenoh::prelude::sync::*;

use super::msgpack::{self, Value as Msg};
use super::protocol::{self, Topics};
use super::{Gr1Config, Gr1Transport, TransportError};
use crate::hardware::HalError;

fn zerr(key: &str, e: impl std::fmt::Display) -> TransportError {
    TransportError::Other {
        key: key.into(),
        message: e.to_string(),
    }
}

fn config(connect: &[String], listen: &[String]) -> Result<zenoh::config::Config, TransportError> {
    let mut c = zenoh::config::Config::default();
    let list = |v: &[String]| serde_json::to_string(v).unwrap_or_else(|_| "[]".to_string());
    for (k, v) in [
        ("mode", "\"peer\"".to_string()),
        ("connect/endpoints", list(connect)),
        ("listen/endpoints", list(listen)),
        ("scouting/multicast/enabled", "false".to_string()),
        ("scouting/gossip/enabled", "false".to_string()),
    ] {
        c.insert_json5(k, &v)
            .map_err(|e| zerr(k, format!("{e:?}")))?;
    }
    Ok(c)
}

pub struct ZenohTransport {
    session: Arc<zenoh::Session>,
    latest: Arc<Mutex<HashMap<String, Vec<u8>>>>,
    subscribers: Vec<zenoh::subscriber::Subscriber<'static, ()>>,
    query_timeout: Duration,
}

impl ZenohTransport {
    pub fn open(cfg: &Gr1Config) -> Result<Self, HalError> {
        Self::connect(
            &cfg.endpoint(),
            Duration::from_millis(cfg.query_timeout_ms.max(1)),
        )
        .map_err(|e| HalError::Disconnected {
            backend: "gr1".into(),
            message: format!("{}: {e}", cfg.endpoint()),
        })
    }

    /// Opens a session connected to `endpoint` (`tcp/<ip>:<port>`).
    pub fn connect(endpoint: &str, query_timeout: Duration) -> Result<Self, TransportError> {
        let c = config(&[endpoint.to_string()], &[])?;
        let session = zenoh::open(c).res().map_err(|e| zerr(endpoint, e))?;
        Ok(Self {
            session: session.into_arc(),
            latest: Arc::default(),
            subscribers: Vec::new(),
            query_timeout,
        })
    }
}

impl Gr1Transport for ZenohTransport {
    fn subscribe(&mut self, key: &str) -> Result<(), TransportError> {
        let latest = self.latest.clone();
        let k = key.to_string();
        let sub = self
            .session
            .declare_subscriber(key)
            .callback(move |s: Sample| {
                if let Ok(mut m) = latest.lock() {
                    m.insert(k.clone(), s.value.payload.contiguous().into_owned());
                }
            })
            .res()
            .map_err(|e| zerr(key, e))?;
        self.subscribers.push(sub);
        Ok(())
    }

    fn take_latest(&mut self, key: &str) -> Result<Option<Vec<u8>>, TransportError> {
        let mut m = self
            .latest
            .lock()
            .map_err(|_| zerr(key, "subscriber callback panicked"))?;
        Ok(m.remove(key))
    }

    fn publish(&mut self, key: &str, payload: &[u8]) -> Result<(), TransportError> {
        self.session
            .put(key, payload.to_vec())
            .congestion_control(CongestionControl::Drop)
            .priority(Priority::RealTime)
            .res()
            .map_err(|e| zerr(key, e))
    }

    fn query(&mut self, key: &str, value: Option<&[u8]>) -> Result<Vec<u8>, TransportError> {
        let mut get = self.session.get(key).timeout(self.query_timeout);
        if let Some(v) = value {
            get = get.with_value(v.to_vec());
        }
        let replies = get.res().map_err(|e| zerr(key, e))?;
        let timeout = TransportError::Timeout {
            key: key.into(),
            timeout_ms: self.query_timeout.as_millis() as u64,
        };
        let reply = replies
            .recv_timeout(self.query_timeout + Duration::from_millis(100))
            .map_err(|_| timeout)?;
        match reply.sample {
            Ok(s) => Ok(s.value.payload.contiguous().into_owned()),
            Err(v) => Err(zerr(
                key,
                format!(
                    "error reply: {}",
                    String::from_utf8_lossy(&v.payload.contiguous())
                ),
            )),
        }
    }
}

/// What the stand-in server saw.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct StandInLog {
    /// Service calls: (key, decoded value).
    pub calls: Vec<(String, Option<Msg>)>,
    /// Position commands received (32 values each, as sent).
    pub commands: Vec<Vec<f64>>,
    pub enabled: bool,
}

/// A stand-in for the Fourier robot server on a listening endpoint: it publishes the joint state
/// (degrees) from a thread, answers `robot/info`, `control/enable`, `control/modes` and
/// `control/gains`, and moves its joints to every position command it receives (radians).
pub struct StandInServer {
    session: Option<Arc<zenoh::Session>>,
    pub log: Arc<Mutex<StandInLog>>,
    running: Arc<AtomicBool>,
    publisher: Option<std::thread::JoinHandle<()>>,
    _queryables: Vec<zenoh::queryable::Queryable<'static, ()>>,
    _subscriber: Option<zenoh::subscriber::Subscriber<'static, ()>>,
}

impl StandInServer {
    /// Listens on `endpoint` (e.g. `tcp/127.0.0.1:7447`) with the joints at `positions_deg`.
    pub fn start(
        endpoint: &str,
        topics: &Topics,
        positions_deg: [f64; 32],
    ) -> Result<Self, TransportError> {
        let session = zenoh::open(config(&[], &[endpoint.to_string()])?)
            .res()
            .map_err(|e| zerr(endpoint, e))?
            .into_arc();
        let log: Arc<Mutex<StandInLog>> = Arc::default();
        let joints = Arc::new(Mutex::new(positions_deg));
        let mut queryables = Vec::new();
        for key in [
            topics.info(),
            topics.enable(),
            topics.modes(),
            topics.gains(),
        ] {
            let log = log.clone();
            let k = key.clone();
            let enable_key = topics.enable();
            let q = session
                .declare_queryable(&key)
                .callback(move |query: zenoh::queryable::Query| {
                    let value = query
                        .value()
                        .and_then(|v| msgpack::decode(&v.payload.contiguous()).ok());
                    if let Ok(mut l) = log.lock() {
                        if k == enable_key {
                            l.enabled = value == Some(Msg::from("ON"));
                        }
                        l.calls.push((k.clone(), value));
                    }
                    let reply = msgpack::encode(&Msg::from("OK"));
                    let _ = query
                        .reply(Ok(Sample::new(query.key_expr().clone(), reply)))
                        .res();
                })
                .res()
                .map_err(|e| zerr(&key, e))?;
            queryables.push(q);
        }
        let cmd_key = topics.command_position();
        let (log2, joints2) = (log.clone(), joints.clone());
        let subscriber = session
            .declare_subscriber(&cmd_key)
            .callback(move |s: Sample| {
                let Ok(v) = msgpack::decode(&s.value.payload.contiguous()) else {
                    return;
                };
                let Ok(values) = msgpack::to_f64_vec(&v) else {
                    return;
                };
                if values.len() != 32 {
                    return;
                }
                if let (Ok(mut l), Ok(mut j)) = (log2.lock(), joints2.lock()) {
                    if l.enabled {
                        for i in protocol::UPPER_START..32 {
                            j[i] = values[i].to_degrees();
                        }
                    }
                    l.commands.push(values);
                }
            })
            .res()
            .map_err(|e| zerr(&cmd_key, e))?;
        let running = Arc::new(AtomicBool::new(true));
        let (run2, sess2, pos_key) = (running.clone(), session.clone(), topics.joint_position());
        let publisher = std::thread::spawn(move || {
            while run2.load(Ordering::SeqCst) {
                let deg = joints.lock().map(|j| *j).unwrap_or([0.0; 32]);
                let payload = msgpack::encode(&msgpack::ndarray_f64(&deg));
                let _ = sess2.put(&pos_key, payload).res();
                std::thread::sleep(Duration::from_millis(5));
            }
        });
        Ok(Self {
            session: Some(session),
            log,
            running,
            publisher: Some(publisher),
            _queryables: queryables,
            _subscriber: Some(subscriber),
        })
    }

    /// Stops publishing and closes the session (the robot "goes away").
    pub fn stop(&mut self) {
        self.running.store(false, Ordering::SeqCst);
        if let Some(p) = self.publisher.take() {
            let _ = p.join();
        }
        self._subscriber = None;
        self._queryables.clear();
        if let Some(s) = self.session.take() {
            if let Ok(s) = Arc::try_unwrap(s) {
                let _ = s.close().res();
            }
        }
    }
}

impl Drop for StandInServer {
    fn drop(&mut self) {
        self.stop();
    }
}
