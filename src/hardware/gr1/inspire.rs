//! The Inspire RH56 hand's framed protocol (reference section 3.7), as sent raw in UDP datagrams
//! to the GR1's hand bridges (192.168.137.19 / .39, port 2333), plus a blocking UDP client.
//!
//! Request frames: `EB 90 | id | len | cmd | addr_lo addr_hi | payload | checksum`, where
//! `len` counts cmd + address + payload, `cmd` is 0x12 (write) or 0x11 (read; the payload is the
//! number of bytes to read), and the checksum is the low byte of the sum of every byte from `id`
//! to the last payload byte. Replies have the header `90 EB` and the same layout; register values
//! are little-endian i16, one per DoF in register order (little, ring, middle, index, thumb bend,
//! thumb rotation), 0..=1000 with 1000 = fully open. Our hand channels are that value / 1000.
//!
//! Sources of every constant (commits: YanjieZe/Humanoid-Teleoperation 8221c58, "H-T"; PyPI
//! `fourier-dhx` 0.0.2, Fourier's hand SDK, whose source is only in the wheel):
//! - port 2333, the two bridge addresses, the 0.1 s timeout, the frame layout and checksum, the
//!   ANGLE_SET write (`EB 90 id 0F 12 CE 05`, 20 bytes) and the ANGLE_ACT read (`EB 90 id 04 11
//!   0A 06 0C`, reply data from byte 7): H-T `teleop-zenoh/communication.py`,
//!   `HandCommunication.__init__`, `_angle_set`, `get_angle`, `UDPServer.__init__`; the same
//!   bytes in fourier-dhx `fourier_dhx/sdk/InspireHand.py`, `set_angle`, `get_angle`;
//! - CLEAR_ERROR, SPEED_SET, FORCE_SET, ERROR and STATUS: fourier-dhx `InspireHand.clean_error`
//!   (`EC 03`), `set_speed` (`F2 05`), `set_force_limit` (`DA 05`), `get_errorcode` (`46 06`,
//!   6 bytes), `get_status` (`4C 06`, 6 bytes). The register names are ours (the sources have
//!   only the address bytes; community Inspire demos use the same decimal numbers);
//! - the write reply and its check (bytes 4-5 of the reply against the request's):
//!   fourier-dhx `InspireHand.Send_Messages`; H-T's `send_hand_cmd` also reads a datagram after
//!   each write.

use std::net::{SocketAddr, UdpSocket};
use std::time::Duration;

pub const REQUEST_HEADER: [u8; 2] = [0xEB, 0x90];
pub const REPLY_HEADER: [u8; 2] = [0x90, 0xEB];
pub const CMD_READ: u8 = 0x11;
pub const CMD_WRITE: u8 = 0x12;
/// Target angles, 6 x i16 (byte address 1486).
pub const ANGLE_SET: u16 = 1486;
/// Measured angles, 6 x i16 (byte address 1546).
pub const ANGLE_ACT: u16 = 1546;
/// Writing 1 clears latched errors (byte address 1004).
pub const CLEAR_ERROR: u16 = 1004;
/// Force limit per DoF, 6 x i16 in 0..=1000 (byte address 1498).
pub const FORCE_SET: u16 = 1498;
/// Speed per DoF, 6 x i16 in 0..=1000 (byte address 1522).
pub const SPEED_SET: u16 = 1522;
/// Latched error code per DoF, 6 x u8 (byte address 1606).
pub const ERROR: u16 = 1606;
/// Status per DoF, 6 x u8 (byte address 1612).
pub const STATUS: u16 = 1612;
/// Degrees of freedom per hand.
pub const DOF: usize = 6;
/// The register value of a fully open DoF.
pub const FULL_SCALE: i16 = 1000;

#[derive(Clone, Debug, thiserror::Error, PartialEq)]
pub enum InspireError {
    #[error("inspire frame is {len} bytes; at least {min} needed")]
    TooShort { len: usize, min: usize },
    #[error("inspire frame byte {byte}: header 0x{got:02x}, expected 0x{expected:02x}")]
    BadHeader { byte: usize, got: u8, expected: u8 },
    #[error("inspire frame byte 3: length field {field} says {expected_total} bytes in all, the frame has {got}")]
    BadLength {
        field: u8,
        expected_total: usize,
        got: usize,
    },
    #[error("inspire frame byte {byte}: checksum 0x{got:02x}, computed 0x{expected:02x}")]
    BadChecksum { byte: usize, got: u8, expected: u8 },
    #[error("inspire frame byte 2: reply from hand id {got}, asked hand {expected}")]
    WrongId { got: u8, expected: u8 },
    #[error("inspire frame byte 4: command 0x{got:02x}, expected 0x{expected:02x}")]
    WrongCommand { got: u8, expected: u8 },
    #[error("inspire frame bytes 5-6: register {got}, expected {expected}")]
    WrongRegister { got: u16, expected: u16 },
    #[error("inspire reply carries {got} data bytes, {expected} expected")]
    WrongPayload { got: usize, expected: usize },
    #[error("inspire payload of {0} bytes does not fit one frame (at most 252)")]
    PayloadTooLong(usize),
    #[error("hand channel {index} is {value}; openings are finite values in [0, 1]")]
    BadOpening { index: usize, value: f32 },
    #[error("hand at {addr}: {message}")]
    Io { addr: String, message: String },
    #[error("no valid reply within {waited_ms:.1} ms{}", refused_note(.refused))]
    NoReply {
        waited_ms: f64,
        /// Why the last datagram that did arrive was not the awaited reply.
        refused: Option<Box<InspireError>>,
    },
}

fn refused_note(refused: &Option<Box<InspireError>>) -> String {
    refused
        .as_ref()
        .map(|e| format!(" (a datagram was refused: {e})"))
        .unwrap_or_default()
}

/// The low byte of the sum of `bytes`.
pub fn checksum(bytes: &[u8]) -> u8 {
    bytes.iter().fold(0u8, |acc, b| acc.wrapping_add(*b))
}

fn frame(header: [u8; 2], id: u8, cmd: u8, register: u16, payload: &[u8]) -> Vec<u8> {
    let mut f = Vec::with_capacity(payload.len() + 8);
    f.extend_from_slice(&header);
    f.push(id);
    f.push(payload.len() as u8 + 3);
    f.push(cmd);
    f.extend_from_slice(&register.to_le_bytes());
    f.extend_from_slice(payload);
    f.push(checksum(&f[2..]));
    f
}

/// A write request: `payload` bytes into `register` of hand `id`.
pub fn write_frame(id: u8, register: u16, payload: &[u8]) -> Result<Vec<u8>, InspireError> {
    if payload.len() > 252 {
        return Err(InspireError::PayloadTooLong(payload.len()));
    }
    Ok(frame(REQUEST_HEADER, id, CMD_WRITE, register, payload))
}

/// A read request for `nbytes` bytes from `register`.
pub fn read_frame(id: u8, register: u16, nbytes: u8) -> Vec<u8> {
    frame(REQUEST_HEADER, id, CMD_READ, register, &[nbytes])
}

/// A reply frame as a hand (or a test stand-in) sends it.
pub fn reply_frame(id: u8, cmd: u8, register: u16, data: &[u8]) -> Vec<u8> {
    frame(REPLY_HEADER, id, cmd, register, data)
}

/// Register values (0..=1000) of six openings in [0, 1]; anything else is refused, never clamped
/// silently (the safety layer upstream has already limited the openings).
pub fn openings_to_units(openings: &[f32; DOF]) -> Result<[i16; DOF], InspireError> {
    let mut units = [0i16; DOF];
    for (i, &u) in openings.iter().enumerate() {
        if !(0.0..=1.0).contains(&u) {
            return Err(InspireError::BadOpening { index: i, value: u });
        }
        units[i] = (u * FULL_SCALE as f32).round() as i16;
    }
    Ok(units)
}

/// Openings in [0, 1] of register values (out-of-range readings are clamped: a hand reports
/// slightly beyond its span near the end stops).
pub fn units_to_openings(units: &[i16; DOF]) -> [f32; DOF] {
    units.map(|v| (v as f32 / FULL_SCALE as f32).clamp(0.0, 1.0))
}

/// The ANGLE_SET write (20 bytes) commanding six openings.
pub fn angle_set_frame(id: u8, openings: &[f32; DOF]) -> Result<Vec<u8>, InspireError> {
    let units = openings_to_units(openings)?;
    let payload: Vec<u8> = units.iter().flat_map(|v| v.to_le_bytes()).collect();
    write_frame(id, ANGLE_SET, &payload)
}

/// The ANGLE_ACT read request (9 bytes).
pub fn angle_read_frame(id: u8) -> Vec<u8> {
    read_frame(id, ANGLE_ACT, (DOF * 2) as u8)
}

/// A parsed frame (request or reply).
#[derive(Clone, Debug, PartialEq)]
pub struct Frame {
    pub id: u8,
    pub cmd: u8,
    pub register: u16,
    pub payload: Vec<u8>,
}

/// Parses one frame with the given header, checking length and checksum; errors name the byte.
pub fn parse_frame(bytes: &[u8], header: [u8; 2]) -> Result<Frame, InspireError> {
    const MIN: usize = 8;
    if bytes.len() < MIN {
        return Err(InspireError::TooShort {
            len: bytes.len(),
            min: MIN,
        });
    }
    for (i, &expected) in header.iter().enumerate() {
        if bytes[i] != expected {
            return Err(InspireError::BadHeader {
                byte: i,
                got: bytes[i],
                expected,
            });
        }
    }
    let field = bytes[3];
    let expected_total = field as usize + 5;
    if field < 3 || expected_total != bytes.len() {
        return Err(InspireError::BadLength {
            field,
            expected_total,
            got: bytes.len(),
        });
    }
    let last = bytes.len() - 1;
    let expected = checksum(&bytes[2..last]);
    if bytes[last] != expected {
        return Err(InspireError::BadChecksum {
            byte: last,
            got: bytes[last],
            expected,
        });
    }
    Ok(Frame {
        id: bytes[2],
        cmd: bytes[4],
        register: u16::from_le_bytes([bytes[5], bytes[6]]),
        payload: bytes[7..last].to_vec(),
    })
}

/// A reply from hand `id` to command `cmd` on `register`, checked field by field.
pub fn parse_reply(bytes: &[u8], id: u8, cmd: u8, register: u16) -> Result<Frame, InspireError> {
    let f = parse_frame(bytes, REPLY_HEADER)?;
    if f.id != id {
        return Err(InspireError::WrongId {
            got: f.id,
            expected: id,
        });
    }
    if f.cmd != cmd {
        return Err(InspireError::WrongCommand {
            got: f.cmd,
            expected: cmd,
        });
    }
    if f.register != register {
        return Err(InspireError::WrongRegister {
            got: f.register,
            expected: register,
        });
    }
    Ok(f)
}

/// The data bytes of a read reply: `nbytes` from `register` of hand `id`.
pub fn parse_read_reply(
    bytes: &[u8],
    id: u8,
    register: u16,
    nbytes: usize,
) -> Result<Vec<u8>, InspireError> {
    let f = parse_reply(bytes, id, CMD_READ, register)?;
    if f.payload.len() != nbytes {
        return Err(InspireError::WrongPayload {
            got: f.payload.len(),
            expected: nbytes,
        });
    }
    Ok(f.payload)
}

/// The reply to a write of `register` on hand `id`: the command and register echoed, as
/// Fourier's driver checks (`InspireHand.Send_Messages`, fourier-dhx: bytes 4-5 of the reply
/// against the request's). Returns its data bytes (one status byte on the RH56; what its value
/// means is not in the public sources, so it is returned, not judged).
pub fn parse_write_reply(bytes: &[u8], id: u8, register: u16) -> Result<Vec<u8>, InspireError> {
    Ok(parse_reply(bytes, id, CMD_WRITE, register)?.payload)
}

/// The reply a hand sends to a write (one status byte, 1).
pub fn write_reply_frame(id: u8, register: u16) -> Vec<u8> {
    reply_frame(id, CMD_WRITE, register, &[1])
}

/// The six register values of an ANGLE_ACT read reply from hand `id`.
pub fn parse_angle_reply(bytes: &[u8], id: u8) -> Result<[i16; DOF], InspireError> {
    let payload = parse_read_reply(bytes, id, ANGLE_ACT, DOF * 2)?;
    let mut units = [0i16; DOF];
    for (i, c) in payload.chunks_exact(2).enumerate() {
        units[i] = i16::from_le_bytes([c[0], c[1]]);
    }
    Ok(units)
}

/// One hand's link: datagrams out and in. The exchange logic (matching replies, retries, the tick
/// budget) lives in [`super::hands`].
pub trait HandLink: Send {
    fn send(&mut self, frame: &[u8]) -> Result<(), InspireError>;
    /// The next datagram to arrive within `timeout`, or `None` when none did.
    fn receive(&mut self, timeout: Duration) -> Result<Option<Vec<u8>>, InspireError>;
}

/// A hand reached over UDP (the GR1's Ethernet-to-RS485 bridges).
pub struct UdpHand {
    socket: UdpSocket,
    addr: SocketAddr,
}

impl UdpHand {
    pub fn connect(addr: SocketAddr) -> Result<Self, InspireError> {
        let io = |e: std::io::Error| InspireError::Io {
            addr: addr.to_string(),
            message: e.to_string(),
        };
        let bind: SocketAddr = if addr.is_ipv4() {
            SocketAddr::from(([0, 0, 0, 0], 0))
        } else {
            SocketAddr::from(([0u16; 8], 0))
        };
        let socket = UdpSocket::bind(bind).map_err(io)?;
        socket.connect(addr).map_err(io)?;
        Ok(Self { socket, addr })
    }

    fn io(&self, e: std::io::Error) -> InspireError {
        InspireError::Io {
            addr: self.addr.to_string(),
            message: e.to_string(),
        }
    }
}

impl HandLink for UdpHand {
    fn send(&mut self, frame: &[u8]) -> Result<(), InspireError> {
        self.socket.send(frame).map(|_| ()).map_err(|e| self.io(e))
    }

    fn receive(&mut self, timeout: Duration) -> Result<Option<Vec<u8>>, InspireError> {
        // A zero timeout means "block forever" to the socket: wait at least a microsecond.
        let timeout = timeout.max(Duration::from_micros(1));
        self.socket
            .set_read_timeout(Some(timeout))
            .map_err(|e| self.io(e))?;
        let mut buf = [0u8; 512];
        match self.socket.recv(&mut buf) {
            Ok(n) => Ok(Some(buf[..n].to_vec())),
            Err(e)
                if matches!(
                    e.kind(),
                    std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                ) =>
            {
                Ok(None)
            }
            Err(e) => Err(self.io(e)),
        }
    }
}
