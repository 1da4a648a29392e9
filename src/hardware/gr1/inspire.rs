//! The Inspire RH56 hand's framed protocol (reference section 3.7), as sent raw in UDP datagrams
//! to the GR1's hand bridges (192.168.137.19 / .39, port 2333), plus a blocking UDP client.
//!
//! Request frames: `EB 90 | id | len | cmd | addr_lo addr_hi | payload | checksum`, where
//! `len` counts cmd + address + payload, `cmd` is 0x12 (write) or 0x11 (read; the payload is the
//! number of bytes to read), and the checksum is the low byte of the sum of every byte from `id`
//! to the last payload byte. Replies have the header `90 EB` and the same layout; register values
//! are little-endian i16, one per DoF in register order (little, ring, middle, index, thumb bend,
//! thumb rotation), 0..=1000 with 1000 = fully open. Our hand channels are that value / 1000.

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
/// Degrees of freedom per hand.
pub const DOF: usize = 6;
/// The register value of a fully open DoF.
pub const FULL_SCALE: i16 = 1000;

#[derive(Debug, thiserror::Error, PartialEq)]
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

/// The six register values of an ANGLE_ACT read reply from hand `id`.
pub fn parse_angle_reply(bytes: &[u8], id: u8) -> Result<[i16; DOF], InspireError> {
    let f = parse_frame(bytes, REPLY_HEADER)?;
    if f.id != id {
        return Err(InspireError::WrongId {
            got: f.id,
            expected: id,
        });
    }
    if f.cmd != CMD_READ {
        return Err(InspireError::WrongCommand {
            got: f.cmd,
            expected: CMD_READ,
        });
    }
    if f.register != ANGLE_ACT {
        return Err(InspireError::WrongRegister {
            got: f.register,
            expected: ANGLE_ACT,
        });
    }
    if f.payload.len() != DOF * 2 {
        return Err(InspireError::WrongPayload {
            got: f.payload.len(),
            expected: DOF * 2,
        });
    }
    let mut units = [0i16; DOF];
    for (i, c) in f.payload.chunks_exact(2).enumerate() {
        units[i] = i16::from_le_bytes([c[0], c[1]]);
    }
    Ok(units)
}

/// One hand's link: send a request datagram, optionally wait for the reply.
pub trait HandLink: Send {
    fn send(&mut self, frame: &[u8]) -> Result<(), InspireError>;
    fn request(&mut self, frame: &[u8]) -> Result<Vec<u8>, InspireError>;
}

/// A hand reached over UDP (the GR1's Ethernet-to-RS485 bridges). Blocking with a timeout, as
/// the reference deployment does (0.1 s).
pub struct UdpHand {
    socket: UdpSocket,
    addr: SocketAddr,
    pub id: u8,
}

impl UdpHand {
    pub fn connect(addr: SocketAddr, id: u8, timeout: Duration) -> Result<Self, InspireError> {
        let io = |e: std::io::Error| InspireError::Io {
            addr: addr.to_string(),
            message: e.to_string(),
        };
        let bind: SocketAddr = if addr.is_ipv4() {
            "0.0.0.0:0".parse().map_err(|_| InspireError::Io {
                addr: addr.to_string(),
                message: "bad bind address".into(),
            })?
        } else {
            "[::]:0".parse().map_err(|_| InspireError::Io {
                addr: addr.to_string(),
                message: "bad bind address".into(),
            })?
        };
        let socket = UdpSocket::bind(bind).map_err(io)?;
        socket.set_read_timeout(Some(timeout)).map_err(io)?;
        socket.connect(addr).map_err(io)?;
        Ok(Self { socket, addr, id })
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

    fn request(&mut self, frame: &[u8]) -> Result<Vec<u8>, InspireError> {
        self.send(frame)?;
        let mut buf = [0u8; 512];
        let n = self.socket.recv(&mut buf).map_err(|e| self.io(e))?;
        Ok(buf[..n].to_vec())
    }
}

/// Reads the six openings of hand `id` over `link`.
pub fn read_openings(link: &mut dyn HandLink, id: u8) -> Result<[f32; DOF], InspireError> {
    let reply = link.request(&angle_read_frame(id))?;
    Ok(units_to_openings(&parse_angle_reply(&reply, id)?))
}

/// Commands six openings of hand `id` over `link` (fire and forget: the write reply is not awaited,
/// so a slow hand never stalls the control tick).
pub fn command_openings(
    link: &mut dyn HandLink,
    id: u8,
    openings: &[f32; DOF],
) -> Result<(), InspireError> {
    link.send(&angle_set_frame(id, openings)?)
}
