//! The two Inspire hands as the GR1 backend drives them, each behind its UDP bridge.
//!
//! - **Every request is answered.** The RH56 answers each register write with a reply frame
//!   (command 0x12 and the register echoed; Fourier's `InspireHand.Send_Messages` in `fourier-dhx`
//!   reads it after every write and compares bytes 4-5 with the request's). The write reply is
//!   read and checked here, so it can never be taken for the next read's reply; a datagram that
//!   is not the awaited reply (a late answer to an earlier request that timed out) is dropped
//!   and counted.
//! - **A lost datagram is not a fault.** A request without a valid reply is sent once more within
//!   the tick ([`HandsConfig::retries`]); a tick whose exchange still failed keeps the last
//!   measured openings, and only [`HandsConfig::max_consecutive_failures`] failed ticks in a row
//!   end the run (the watchdog then holds the arms).
//! - **The hand I/O of a tick is bounded**: the reads of both hands share half of
//!   [`HandsConfig::tick_budget_ms`], the writes the other half, so two slow hands cannot eat
//!   the state-age budget the way two blocking 100 ms round trips per tick (iDP3's timeout)
//!   would. What it cost is measured per hand ([`HandStats`]).
//! - **Start-up** clears latched errors (CLEAR_ERROR), writes the speed and force presets when
//!   configured (SPEED_SET, FORCE_SET) and reads the ERROR and STATUS registers, which the
//!   deployment logs. During the run one of the two is read again every
//!   [`HandsConfig::health_every_ticks`] ticks (ERROR and STATUS in turn), inside the reads'
//!   share of the tick budget and only when the share has room; the deployment records every
//!   change. A health read that goes unanswered is counted, never a fault.

use std::net::SocketAddr;
use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};

use super::inspire::{self, HandLink, InspireError, UdpHand, DOF};
use crate::hardware::HalError;
use crate::util::InvalidConfig;

/// Addresses, ids and timing of the Inspire hands.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct HandsConfig {
    /// `ip:port` of the left hand's bridge; `None` = no left hand (its channels hold 1.0 = open).
    /// Fourier's Inspire configurations put the left hand at .19 and the right at .39; iDP3's
    /// code swaps them with a flag, so check on the robot which hand moves (README).
    pub left: Option<String>,
    pub right: Option<String>,
    /// Inspire device id on the RS-485 bus behind each bridge.
    pub id: u8,
    /// How long one try of a request waits for its reply (ms). A 20-byte request and its 20-byte
    /// reply take 3.5 ms on the 115200-baud RS-485 line behind the bridge.
    pub timeout_ms: u64,
    /// Further tries of a request that got no valid reply, within the same tick.
    pub retries: u32,
    /// The hand I/O of one control tick, both hands (ms): reads and writes get half each.
    pub tick_budget_ms: u64,
    /// Ticks in a row without a valid reply from one hand before the run ends with an error.
    pub max_consecutive_failures: u32,
    /// How long each start-up request waits (ms): the reference deployment's 100.
    pub startup_timeout_ms: u64,
    /// Speed preset per DoF (0..=1000, register order) written at start-up; `None` keeps the
    /// hand's.
    pub speed: Option<[u16; DOF]>,
    /// Force limit per DoF (0..=1000) written at start-up; `None` keeps the hand's.
    pub force: Option<[u16; DOF]>,
    /// Every this many ticks one hand register of ERROR and STATUS (in turn) is read again;
    /// 0 reads them only at start-up.
    pub health_every_ticks: u64,
    /// Which hand each command block drives. `by-side` (default): the state's and the command's
    /// left block both belong to `left`. `idp3`: as iDP3's deploy and teleoperation send them
    /// (`send_hand_cmd(hand[6:], hand[:6])` with the signature `(left, right)`), the command's
    /// first block goes to `right` and its second to `left`, while reads stay left then right;
    /// for policies trained on iDP3's recorded data, whose hand blocks follow that order.
    pub command_order: HandOrder,
}

/// How the two hand blocks of a command map onto the two hands.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum HandOrder {
    #[default]
    BySide,
    Idp3,
}

impl Default for HandsConfig {
    fn default() -> Self {
        Self {
            left: Some("192.168.137.19:2333".into()),
            right: Some("192.168.137.39:2333".into()),
            id: 1,
            timeout_ms: 5,
            retries: 1,
            tick_budget_ms: 24,
            max_consecutive_failures: 5,
            startup_timeout_ms: 100,
            speed: None,
            force: None,
            health_every_ticks: 15,
            command_order: HandOrder::BySide,
        }
    }
}

impl HandsConfig {
    pub fn validate(&self) -> Result<(), InvalidConfig> {
        let bad = |field: &str, value: String, why: &str| {
            Err(InvalidConfig::new(field, value, why).within("hands"))
        };
        for (field, v) in [("left", &self.left), ("right", &self.right)] {
            if let Some(a) = v {
                if a.parse::<SocketAddr>().is_err() {
                    return bad(field, format!("\"{a}\""), "not an ip:port address");
                }
            }
        }
        for (field, v) in [
            ("timeout_ms", self.timeout_ms),
            ("tick_budget_ms", self.tick_budget_ms),
            ("startup_timeout_ms", self.startup_timeout_ms),
        ] {
            if v == 0 {
                return bad(field, v.to_string(), "must be at least 1 ms");
            }
        }
        if self.max_consecutive_failures == 0 {
            return bad(
                "max_consecutive_failures",
                "0".into(),
                "must be at least 1 (a single lost datagram would end the run)",
            );
        }
        for (field, v) in [("speed", &self.speed), ("force", &self.force)] {
            if let Some(values) = v {
                if let Some(x) = values.iter().find(|&&x| x > 1000) {
                    return bad(field, x.to_string(), "register values lie in 0..=1000");
                }
            }
        }
        Ok(())
    }
}

/// What one hand's exchanges cost and met over a run.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct HandStats {
    /// Requests sent (a retry counts again).
    pub requests: u64,
    /// Requests sent again within their tick after a try without a valid reply.
    pub retries: u64,
    /// Reads or writes that got no valid reply after their retries.
    pub failures: u64,
    /// Datagrams dropped while awaiting a reply (late answers to earlier requests, garbage).
    pub stale: u64,
    /// Per-tick I/O (read and write together) of this hand: the longest and the total (ms),
    /// over `ticks` ticks.
    pub io_ms_max: f64,
    pub io_ms_total: f64,
    pub ticks: u64,
    /// The ERROR and STATUS registers (6 bytes each, one per DoF) as last read.
    pub errors: Vec<u8>,
    pub status: Vec<u8>,
    /// Health reads during the run, and those that got no valid reply in the tick's time.
    pub health_reads: u64,
    pub health_misses: u64,
}

struct Slot {
    name: &'static str,
    link: Box<dyn HandLink>,
    openings: [f32; DOF],
    consecutive: u32,
    /// This tick's I/O so far (ms): the read adds to it, the write closes the tick.
    tick_ms: f64,
    stats: HandStats,
}

/// The hands of one robot (either may be absent).
pub struct InspireHands {
    config: HandsConfig,
    slots: [Option<Slot>; 2],
}

fn hand_err(side: &str, e: impl std::fmt::Display) -> HalError {
    HalError::Backend {
        backend: "gr1".into(),
        message: format!("{side} hand: {e}"),
    }
}

/// Sends `request` and waits for the reply `parse` accepts, each try at most `timeout` and none
/// past `deadline`; datagrams `parse` refuses are dropped and counted as stale.
fn exchange<T>(
    link: &mut dyn HandLink,
    request: &[u8],
    tries: u32,
    timeout: Duration,
    deadline: Instant,
    stats: &mut HandStats,
    parse: impl Fn(&[u8]) -> Result<T, InspireError>,
) -> Result<T, InspireError> {
    let mut refused: Option<Box<InspireError>> = None;
    let mut last: Option<InspireError> = None;
    let no_reply = |start: Instant, refused: &Option<Box<InspireError>>| InspireError::NoReply {
        waited_ms: start.elapsed().as_secs_f64() * 1e3,
        refused: refused.clone(),
    };
    for attempt in 0..tries.max(1) {
        let start = Instant::now();
        if start >= deadline {
            break;
        }
        if attempt > 0 {
            stats.retries += 1;
        }
        stats.requests += 1;
        if let Err(e) = link.send(request) {
            last = Some(e);
            continue;
        }
        let until = (start + timeout).min(deadline);
        loop {
            let left = until.saturating_duration_since(Instant::now());
            let got = match left.is_zero() {
                true => Ok(None),
                false => link.receive(left),
            };
            match got {
                Ok(Some(bytes)) => match parse(&bytes) {
                    Ok(v) => return Ok(v),
                    Err(e) => {
                        stats.stale += 1;
                        refused = Some(Box::new(e));
                    }
                },
                Ok(None) => {
                    last = Some(no_reply(start, &refused));
                    break;
                }
                Err(e) => {
                    last = Some(e);
                    break;
                }
            }
        }
    }
    let last = last.unwrap_or(InspireError::NoReply {
        waited_ms: 0.0,
        refused,
    });
    Err(last)
}

impl InspireHands {
    /// No hands: both hands' channels read open and commands to them go nowhere.
    pub fn none() -> Self {
        Self {
            config: HandsConfig {
                left: None,
                right: None,
                ..HandsConfig::default()
            },
            slots: [None, None],
        }
    }

    /// The hands behind `links` (left, right), not yet started.
    pub fn new(config: HandsConfig, links: [Option<Box<dyn HandLink>>; 2]) -> Self {
        let [l, r] = links;
        let slot = |name, link: Option<Box<dyn HandLink>>| {
            link.map(|link| Slot {
                name,
                link,
                openings: [1.0; DOF],
                consecutive: 0,
                tick_ms: 0.0,
                stats: HandStats::default(),
            })
        };
        Self {
            config,
            slots: [slot("left", l), slot("right", r)],
        }
    }

    /// Opens UDP links to the configured hands.
    pub fn open(config: &HandsConfig) -> Result<Self, HalError> {
        config.validate().map_err(|e| hand_err("config", e))?;
        let open =
            |side: &str, addr: &Option<String>| -> Result<Option<Box<dyn HandLink>>, HalError> {
                let Some(addr) = addr else { return Ok(None) };
                let parsed: SocketAddr = addr.parse().map_err(|_| HalError::Backend {
                    backend: "gr1".into(),
                    message: format!("hands.{side} = \"{addr}\": not an ip:port address"),
                })?;
                let hand = UdpHand::connect(parsed).map_err(|e| hand_err(side, e))?;
                Ok(Some(Box::new(hand)))
            };
        let links = [open("left", &config.left)?, open("right", &config.right)?];
        Ok(Self::new(config.clone(), links))
    }

    /// Clears latched errors, writes the speed and force presets (if configured) and reads the
    /// ERROR and STATUS registers. Any failure here ends the start-up, naming the hand.
    pub fn start(&mut self) -> Result<(), HalError> {
        let id = self.config.id;
        let timeout = Duration::from_millis(self.config.startup_timeout_ms);
        let tries = self.config.retries + 1;
        let mut writes: Vec<(u16, Vec<u8>)> = vec![(inspire::CLEAR_ERROR, vec![1])];
        for (register, values) in [
            (inspire::SPEED_SET, self.config.speed),
            (inspire::FORCE_SET, self.config.force),
        ] {
            if let Some(v) = values {
                writes.push((register, v.iter().flat_map(|x| x.to_le_bytes()).collect()));
            }
        }
        for s in self.slots.iter_mut().flatten() {
            for (register, payload) in &writes {
                let frame = inspire::write_frame(id, *register, payload)
                    .map_err(|e| hand_err(s.name, e))?;
                Turn::unhurried(tries, timeout)
                    .exchange(s, &frame, |b| inspire::parse_write_reply(b, id, *register))
                    .map_err(|e| hand_err(s.name, format!("write of register {register}: {e}")))?;
            }
            for (register, into_errors) in [(inspire::ERROR, true), (inspire::STATUS, false)] {
                let frame = inspire::read_frame(id, register, DOF as u8);
                let bytes = Turn::unhurried(tries, timeout)
                    .exchange(s, &frame, |b| {
                        inspire::parse_read_reply(b, id, register, DOF)
                    })
                    .map_err(|e| hand_err(s.name, format!("read of register {register}: {e}")))?;
                if into_errors {
                    s.stats.errors = bytes;
                } else {
                    s.stats.status = bytes;
                }
            }
            tracing::info!(
                hand = s.name,
                errors = ?s.stats.errors,
                status = ?s.stats.status,
                "inspire hand started (errors cleared)"
            );
        }
        Ok(())
    }

    /// The measured openings, left then right (1.0 = open for an absent hand).
    pub fn openings(&self) -> [[f32; DOF]; 2] {
        std::array::from_fn(|k| self.slots[k].as_ref().map_or([1.0; DOF], |s| s.openings))
    }

    /// Each hand's counters (None for an absent hand).
    pub fn stats(&self) -> [Option<HandStats>; 2] {
        std::array::from_fn(|k| self.slots[k].as_ref().map(|s| s.stats.clone()))
    }

    /// This tick's share for one direction: half the budget from now, the tries and their
    /// timeout.
    fn turn(&self) -> Turn {
        Turn {
            deadline: Instant::now() + Duration::from_micros(self.config.tick_budget_ms * 500),
            tries: self.config.retries + 1,
            timeout: Duration::from_millis(self.config.timeout_ms),
            max_failures: self.config.max_consecutive_failures,
        }
    }

    /// Reads both hands' openings within half the tick budget; a hand without a valid reply keeps
    /// its last openings until `max_consecutive_failures` ticks in a row failed.
    pub fn read(&mut self) -> Result<(), HalError> {
        let id = self.config.id;
        let turn = self.turn();
        let frame = inspire::angle_read_frame(id);
        let every = self.config.health_every_ticks;
        for s in self.slots.iter_mut().flatten() {
            let t0 = Instant::now();
            let got = turn.exchange(s, &frame, |b| inspire::parse_angle_reply(b, id));
            match got {
                Ok(units) => {
                    s.openings = inspire::units_to_openings(&units);
                    s.consecutive = 0;
                }
                Err(e) => {
                    s.tick_ms = t0.elapsed().as_secs_f64() * 1e3;
                    failed(s, "read", e, turn.max_failures)?;
                    continue;
                }
            }
            let due = every > 0 && s.stats.ticks % every == every - 1;
            // Only with room in this tick's share for its one try and still one for the other
            // hand's read after it.
            if due && turn.deadline > Instant::now() + turn.timeout * 2 {
                read_health(s, id, &turn);
            }
            s.tick_ms = t0.elapsed().as_secs_f64() * 1e3;
        }
        Ok(())
    }

    /// Commands both hands' openings (the command's two blocks, mapped by
    /// [`HandsConfig::command_order`]) within half the tick budget, each write's reply awaited
    /// and checked.
    pub fn command(&mut self, blocks: [[f32; DOF]; 2]) -> Result<(), HalError> {
        let openings = match self.config.command_order {
            HandOrder::BySide => blocks,
            HandOrder::Idp3 => [blocks[1], blocks[0]],
        };
        let id = self.config.id;
        let turn = self.turn();
        for (k, slot) in self.slots.iter_mut().enumerate() {
            let Some(s) = slot else { continue };
            // Out-of-range openings are a caller's error, not a lost datagram.
            let frame =
                inspire::angle_set_frame(id, &openings[k]).map_err(|e| hand_err(s.name, e))?;
            let t0 = Instant::now();
            let got = turn.exchange(s, &frame, |b| {
                inspire::parse_write_reply(b, id, inspire::ANGLE_SET).map(|_| ())
            });
            let ms = s.tick_ms + t0.elapsed().as_secs_f64() * 1e3;
            s.tick_ms = 0.0;
            s.stats.ticks += 1;
            s.stats.io_ms_total += ms;
            s.stats.io_ms_max = s.stats.io_ms_max.max(ms);
            match got {
                Ok(()) => s.consecutive = 0,
                Err(e) => failed(s, "write", e, turn.max_failures)?,
            }
        }
        Ok(())
    }
}

/// One direction's share of a tick (see [`InspireHands::turn`]).
#[derive(Clone, Copy)]
struct Turn {
    deadline: Instant,
    tries: u32,
    timeout: Duration,
    max_failures: u32,
}

impl Turn {
    /// One start-up exchange: every try may use its whole timeout.
    fn unhurried(tries: u32, timeout: Duration) -> Self {
        Self {
            deadline: Instant::now() + timeout * tries,
            tries,
            timeout,
            max_failures: 1,
        }
    }

    fn exchange<T>(
        &self,
        s: &mut Slot,
        request: &[u8],
        parse: impl Fn(&[u8]) -> Result<T, InspireError>,
    ) -> Result<T, InspireError> {
        exchange(
            s.link.as_mut(),
            request,
            self.tries,
            self.timeout,
            self.deadline,
            &mut s.stats,
            parse,
        )
    }
}

/// Reads ERROR or STATUS (in turn) once, without retries; a miss is counted, not a fault.
fn read_health(s: &mut Slot, id: u8, turn: &Turn) {
    let register = match s.stats.health_reads % 2 {
        0 => inspire::ERROR,
        _ => inspire::STATUS,
    };
    s.stats.health_reads += 1;
    let frame = inspire::read_frame(id, register, DOF as u8);
    let once = Turn { tries: 1, ..*turn };
    match once.exchange(s, &frame, |b| {
        inspire::parse_read_reply(b, id, register, DOF)
    }) {
        Ok(bytes) if register == inspire::ERROR => {
            if bytes != s.stats.errors {
                tracing::warn!(hand = s.name, errors = ?bytes, "inspire hand error register changed");
            }
            s.stats.errors = bytes;
        }
        Ok(bytes) => s.stats.status = bytes,
        Err(_) => s.stats.health_misses += 1,
    }
}

/// Counts a failed exchange; the run ends only after `max` failed ticks in a row.
fn failed(s: &mut Slot, what: &str, e: InspireError, max: u32) -> Result<(), HalError> {
    s.stats.failures += 1;
    s.consecutive += 1;
    tracing::warn!(hand = s.name, what, error = %e, in_a_row = s.consecutive, "inspire hand exchange failed");
    if s.consecutive >= max {
        return Err(hand_err(
            s.name,
            format!(
                "{} exchanges in a row without a valid reply (last {what}: {e})",
                s.consecutive
            ),
        ));
    }
    Ok(())
}
