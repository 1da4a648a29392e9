//! A minimal protobuf wire-format encoder and decoder.
//!
//! The recordings need only a handful of fixed message types (Foxglove's well-known schemas and
//! the `descriptor.proto` messages that describe them), so encoding them by hand keeps the crate
//! free of `prost`/`protoc` build steps and makes the bytes fully under our control, which the
//! byte-identical-output guarantee relies on.
//!
//! Wire types (<https://protobuf.dev/programming-guides/encoding/>): 0 varint, 1 64-bit,
//! 2 length-delimited, 5 32-bit. Groups (3, 4) are deprecated and rejected by the decoder.

use std::fmt;

/// A malformed protobuf payload: what was wrong, for the caller to wrap with the file name.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct DecodeError(pub String);

impl fmt::Display for DecodeError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::error::Error for DecodeError {}

impl DecodeError {
    fn new(message: impl Into<String>) -> Self {
        Self(message.into())
    }
}

const WIRE_VARINT: u8 = 0;
const WIRE_FIXED64: u8 = 1;
const WIRE_LEN: u8 = 2;
const WIRE_FIXED32: u8 = 5;

/// Appends `v` as a base-128 varint.
pub fn put_varint(buf: &mut Vec<u8>, mut v: u64) {
    while v >= 0x80 {
        buf.push((v as u8 & 0x7f) | 0x80);
        v >>= 7;
    }
    buf.push(v as u8);
}

/// Builds one message into a byte buffer, field by field, in the order the caller writes them.
///
/// Every field is written even when it holds its proto3 default value: that is valid protobuf,
/// keeps presence explicit for `optional` fields, and makes the output independent of any
/// "is default" heuristics.
#[derive(Clone, Debug, Default)]
pub struct Encoder {
    buf: Vec<u8>,
}

impl Encoder {
    pub fn new() -> Self {
        Self::default()
    }

    /// The encoded message.
    pub fn into_bytes(self) -> Vec<u8> {
        self.buf
    }

    fn key(&mut self, field: u32, wire: u8) {
        put_varint(&mut self.buf, (u64::from(field) << 3) | u64::from(wire));
    }

    /// `uint64`, `uint32`, `enum` (non-negative) fields.
    pub fn uint64(&mut self, field: u32, v: u64) {
        self.key(field, WIRE_VARINT);
        put_varint(&mut self.buf, v);
    }

    /// `int64` field (two's complement, so negative values take 10 bytes).
    pub fn int64(&mut self, field: u32, v: i64) {
        self.uint64(field, v as u64);
    }

    /// `int32` and `enum` fields: negative values are sign-extended to 64 bits, as protobuf
    /// requires.
    pub fn int32(&mut self, field: u32, v: i32) {
        self.uint64(field, i64::from(v) as u64);
    }

    pub fn bool(&mut self, field: u32, v: bool) {
        self.uint64(field, u64::from(v));
    }

    pub fn fixed32(&mut self, field: u32, v: u32) {
        self.key(field, WIRE_FIXED32);
        self.buf.extend_from_slice(&v.to_le_bytes());
    }

    pub fn fixed64(&mut self, field: u32, v: u64) {
        self.key(field, WIRE_FIXED64);
        self.buf.extend_from_slice(&v.to_le_bytes());
    }

    /// `double` field: the IEEE-754 bits, little-endian, so the value round-trips exactly.
    pub fn double(&mut self, field: u32, v: f64) {
        self.fixed64(field, v.to_bits());
    }

    pub fn float(&mut self, field: u32, v: f32) {
        self.fixed32(field, v.to_bits());
    }

    /// `bytes` field.
    pub fn bytes(&mut self, field: u32, v: &[u8]) {
        self.key(field, WIRE_LEN);
        put_varint(&mut self.buf, v.len() as u64);
        self.buf.extend_from_slice(v);
    }

    /// `string` field.
    pub fn string(&mut self, field: u32, v: &str) {
        self.bytes(field, v.as_bytes());
    }

    /// Embedded message field, built by `build` into a nested encoder.
    pub fn message(&mut self, field: u32, build: impl FnOnce(&mut Encoder)) {
        let mut inner = Encoder::new();
        build(&mut inner);
        self.bytes(field, &inner.buf);
    }

    /// Packed `repeated double` field (the proto3 default representation).
    pub fn packed_doubles(&mut self, field: u32, values: &[f64]) {
        let mut payload = Vec::with_capacity(values.len() * 8);
        for v in values {
            payload.extend_from_slice(&v.to_bits().to_le_bytes());
        }
        self.bytes(field, &payload);
    }

    /// Packed `repeated uint64`/`int32`/`enum` field (varints).
    pub fn packed_varints(&mut self, field: u32, values: &[u64]) {
        let mut payload = Vec::new();
        for &v in values {
            put_varint(&mut payload, v);
        }
        self.bytes(field, &payload);
    }
}

/// One field value as it appears on the wire; the schema decides how to interpret it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum WireValue<'a> {
    Varint(u64),
    Fixed64(u64),
    Len(&'a [u8]),
    Fixed32(u32),
}

impl<'a> WireValue<'a> {
    fn kind(&self) -> &'static str {
        match self {
            WireValue::Varint(_) => "varint",
            WireValue::Fixed64(_) => "64-bit",
            WireValue::Len(_) => "length-delimited",
            WireValue::Fixed32(_) => "32-bit",
        }
    }

    fn mismatch(&self, field: u32, want: &str) -> DecodeError {
        DecodeError::new(format!(
            "field {field}: expected {want}, found a {} value",
            self.kind()
        ))
    }

    /// A varint field as `u64` (`uint64`, `uint32`, `bool`, `enum`).
    pub fn as_u64(&self, field: u32) -> Result<u64, DecodeError> {
        match *self {
            WireValue::Varint(v) => Ok(v),
            _ => Err(self.mismatch(field, "varint")),
        }
    }

    /// A varint field as `int64`.
    pub fn as_i64(&self, field: u32) -> Result<i64, DecodeError> {
        self.as_u64(field).map(|v| v as i64)
    }

    /// A varint field as `int32`/`enum`: protobuf truncates to the low 32 bits.
    pub fn as_i32(&self, field: u32) -> Result<i32, DecodeError> {
        self.as_u64(field).map(|v| v as u32 as i32)
    }

    pub fn as_bool(&self, field: u32) -> Result<bool, DecodeError> {
        self.as_u64(field).map(|v| v != 0)
    }

    pub fn as_fixed32(&self, field: u32) -> Result<u32, DecodeError> {
        match *self {
            WireValue::Fixed32(v) => Ok(v),
            _ => Err(self.mismatch(field, "fixed32")),
        }
    }

    pub fn as_fixed64(&self, field: u32) -> Result<u64, DecodeError> {
        match *self {
            WireValue::Fixed64(v) => Ok(v),
            _ => Err(self.mismatch(field, "fixed64")),
        }
    }

    pub fn as_double(&self, field: u32) -> Result<f64, DecodeError> {
        self.as_fixed64(field).map(f64::from_bits)
    }

    pub fn as_float(&self, field: u32) -> Result<f32, DecodeError> {
        self.as_fixed32(field).map(f32::from_bits)
    }

    /// A length-delimited field (`bytes`, embedded message, packed repeated).
    pub fn as_bytes(&self, field: u32) -> Result<&'a [u8], DecodeError> {
        match *self {
            WireValue::Len(v) => Ok(v),
            _ => Err(self.mismatch(field, "length-delimited")),
        }
    }

    /// A `string` field; invalid UTF-8 is an error, as in every protobuf runtime.
    pub fn as_str(&self, field: u32) -> Result<&'a str, DecodeError> {
        std::str::from_utf8(self.as_bytes(field)?)
            .map_err(|e| DecodeError::new(format!("field {field}: invalid UTF-8 string: {e}")))
    }

    /// Appends the elements of a `repeated double` field, accepting both the packed and the
    /// unpacked encoding (parsers must accept either).
    pub fn extend_doubles(&self, field: u32, out: &mut Vec<f64>) -> Result<(), DecodeError> {
        match *self {
            WireValue::Fixed64(v) => {
                out.push(f64::from_bits(v));
                Ok(())
            }
            WireValue::Len(bytes) => {
                if bytes.len() % 8 != 0 {
                    return Err(DecodeError::new(format!(
                        "field {field}: packed doubles of {} bytes (not a multiple of 8)",
                        bytes.len()
                    )));
                }
                for c in bytes.chunks_exact(8) {
                    let mut b = [0u8; 8];
                    b.copy_from_slice(c);
                    out.push(f64::from_le_bytes(b));
                }
                Ok(())
            }
            _ => Err(self.mismatch(field, "double or packed doubles")),
        }
    }

    /// Appends the elements of a repeated varint field, packed or unpacked.
    pub fn extend_varints(&self, field: u32, out: &mut Vec<u64>) -> Result<(), DecodeError> {
        match *self {
            WireValue::Varint(v) => {
                out.push(v);
                Ok(())
            }
            WireValue::Len(bytes) => {
                let mut pos = 0;
                while pos < bytes.len() {
                    out.push(read_varint(bytes, &mut pos)?);
                }
                Ok(())
            }
            _ => Err(self.mismatch(field, "varint or packed varints")),
        }
    }
}

/// Reads a varint at `*pos`, advancing it.
pub fn read_varint(data: &[u8], pos: &mut usize) -> Result<u64, DecodeError> {
    let mut v: u64 = 0;
    for i in 0..10 {
        let Some(&b) = data.get(*pos) else {
            return Err(DecodeError::new("message ends inside a varint"));
        };
        *pos += 1;
        if i == 9 && b > 1 {
            return Err(DecodeError::new("varint longer than 64 bits"));
        }
        v |= u64::from(b & 0x7f) << (7 * i);
        if b & 0x80 == 0 {
            return Ok(v);
        }
    }
    Err(DecodeError::new("varint longer than 10 bytes"))
}

/// Iterates over the `(field number, value)` pairs of one serialized message, in wire order.
///
/// After the first error the iterator ends, so `for x in Decoder::new(..) { let (f, v) = x?; }`
/// never loops on a bad buffer.
pub struct Decoder<'a> {
    data: &'a [u8],
    pos: usize,
    failed: bool,
}

impl<'a> Decoder<'a> {
    pub fn new(data: &'a [u8]) -> Self {
        Self {
            data,
            pos: 0,
            failed: false,
        }
    }

    fn take(&mut self, n: usize) -> Result<&'a [u8], DecodeError> {
        let end = self
            .pos
            .checked_add(n)
            .filter(|&end| end <= self.data.len())
            .ok_or_else(|| {
                DecodeError::new(format!(
                    "field of {n} bytes at offset {} runs past the end of a {}-byte message",
                    self.pos,
                    self.data.len()
                ))
            })?;
        let out = &self.data[self.pos..end];
        self.pos = end;
        Ok(out)
    }

    fn next_field(&mut self) -> Result<(u32, WireValue<'a>), DecodeError> {
        let key = read_varint(self.data, &mut self.pos)?;
        let field = u32::try_from(key >> 3)
            .ok()
            .filter(|&f| f != 0 && f < (1 << 29))
            .ok_or_else(|| DecodeError::new(format!("invalid field number {}", key >> 3)))?;
        let value = match (key & 7) as u8 {
            WIRE_VARINT => WireValue::Varint(read_varint(self.data, &mut self.pos)?),
            WIRE_FIXED64 => {
                let mut b = [0u8; 8];
                b.copy_from_slice(self.take(8)?);
                WireValue::Fixed64(u64::from_le_bytes(b))
            }
            WIRE_LEN => {
                let len = read_varint(self.data, &mut self.pos)?;
                let len = usize::try_from(len).map_err(|_| {
                    DecodeError::new(format!("field {field}: length {len} too large"))
                })?;
                WireValue::Len(self.take(len)?)
            }
            WIRE_FIXED32 => {
                let mut b = [0u8; 4];
                b.copy_from_slice(self.take(4)?);
                WireValue::Fixed32(u32::from_le_bytes(b))
            }
            other => {
                return Err(DecodeError::new(format!(
                    "field {field}: unsupported wire type {other}"
                )))
            }
        };
        Ok((field, value))
    }
}

impl<'a> Iterator for Decoder<'a> {
    type Item = Result<(u32, WireValue<'a>), DecodeError>;

    fn next(&mut self) -> Option<Self::Item> {
        if self.failed || self.pos >= self.data.len() {
            return None;
        }
        let item = self.next_field();
        self.failed = item.is_err();
        Some(item)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn varint_round_trip() {
        for v in [0u64, 1, 127, 128, 300, u32::MAX as u64, u64::MAX] {
            let mut buf = Vec::new();
            put_varint(&mut buf, v);
            let mut pos = 0;
            assert_eq!(read_varint(&buf, &mut pos), Ok(v));
            assert_eq!(pos, buf.len());
        }
        // The canonical example from the protobuf encoding guide: 150 = 96 01.
        let mut buf = Vec::new();
        put_varint(&mut buf, 150);
        assert_eq!(buf, [0x96, 0x01]);
    }

    #[test]
    fn fields_round_trip() {
        let mut e = Encoder::new();
        e.int32(1, -5);
        e.double(2, 0.1);
        e.fixed32(3, 24);
        e.string(4, "héllo");
        e.message(5, |m| m.uint64(1, 7));
        e.packed_doubles(6, &[1.5, -2.0]);
        let bytes = e.into_bytes();
        let fields: Vec<_> = Decoder::new(&bytes).collect::<Result<_, _>>().unwrap();
        assert_eq!(fields[0].1.as_i32(1), Ok(-5));
        assert_eq!(fields[1].1.as_double(2), Ok(0.1));
        assert_eq!(fields[2].1.as_fixed32(3), Ok(24));
        assert_eq!(fields[3].1.as_str(4), Ok("héllo"));
        let inner: Vec<_> = Decoder::new(fields[4].1.as_bytes(5).unwrap())
            .collect::<Result<_, _>>()
            .unwrap();
        assert_eq!(inner, vec![(1, WireValue::Varint(7))]);
        let mut d = Vec::new();
        fields[5].1.extend_doubles(6, &mut d).unwrap();
        assert_eq!(d, vec![1.5, -2.0]);
    }

    #[test]
    fn truncated_input_is_an_error_not_a_panic() {
        let mut e = Encoder::new();
        e.string(1, "abcdef");
        e.double(2, 1.0);
        let bytes = e.into_bytes();
        // Byte 8 ends the string field: a cut there is a valid, shorter message.
        let boundary = 2 + "abcdef".len();
        for cut in (1..bytes.len()).filter(|&c| c != boundary) {
            let r: Result<Vec<_>, _> = Decoder::new(&bytes[..cut]).collect();
            assert!(r.is_err(), "cut at {cut} decoded");
        }
        let r: Result<Vec<_>, _> = Decoder::new(&[0xff; 11]).collect();
        assert!(r.is_err());
    }
}
