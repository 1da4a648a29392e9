//! A small MessagePack codec for the subset the Fourier robot server speaks (nil, bools, ints,
//! floats, strings, bins, arrays, maps) plus the msgpack-numpy ndarray map.
//!
//! Why not `rmp`/`rmp-serde`: the payloads are a handful of shapes (32-element arrays, a map of
//! 32-arrays, a string), and the one non-trivial part, msgpack-numpy's `{b"nd": True, ...}` map
//! with bin keys, needs a value-level view anyway; 300 lines of our own code that the golden tests
//! pin byte for byte cost less than a serde data model bent around bin-typed map keys. The encoder
//! picks the smallest representation, as Python's `msgpack.packb` does, so our bytes equal the
//! reference client's.

/// A decoded MessagePack value.
#[derive(Clone, Debug, PartialEq)]
pub enum Value {
    Nil,
    Bool(bool),
    /// Every integer the server sends fits an `i64` (uint64 above `i64::MAX` is rejected).
    Int(i64),
    F32(f32),
    F64(f64),
    Str(String),
    Bin(Vec<u8>),
    Array(Vec<Value>),
    /// Pairs in wire order (msgpack maps are ordered on the wire; keys may be str or bin).
    Map(Vec<(Value, Value)>),
}

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum MsgpackError {
    #[error("msgpack: input ends at byte {at}, {needed} more bytes needed")]
    Truncated { at: usize, needed: usize },
    #[error("msgpack: unsupported type byte 0x{byte:02x} at byte {at}")]
    Unsupported { at: usize, byte: u8 },
    #[error("msgpack: string at byte {at} is not UTF-8")]
    BadUtf8 { at: usize },
    #[error("msgpack: uint64 {value} at byte {at} does not fit i64")]
    IntOverflow { at: usize, value: u64 },
    #[error("msgpack: {extra} bytes left after the value ending at byte {at}")]
    Trailing { at: usize, extra: usize },
    #[error("msgpack: nesting deeper than {0} levels")]
    TooDeep(usize),
    #[error("msgpack-numpy: {0}")]
    Numpy(String),
    #[error("msgpack: expected {expected}, got {got}")]
    Shape { expected: String, got: String },
}

/// Nesting limit: the server's payloads are at most two levels deep; a hostile or corrupt packet
/// cannot recurse the decoder off the stack.
const MAX_DEPTH: usize = 32;

impl Value {
    pub fn str(s: &str) -> Self {
        Value::Str(s.to_string())
    }

    /// The value under `key` in a map whose keys are str or bin (msgpack-numpy uses bin keys).
    pub fn get(&self, key: &str) -> Option<&Value> {
        match self {
            Value::Map(pairs) => pairs.iter().find_map(|(k, v)| match k {
                Value::Str(s) if s == key => Some(v),
                Value::Bin(b) if b == key.as_bytes() => Some(v),
                _ => None,
            }),
            _ => None,
        }
    }

    /// A short name of the variant, for error messages.
    pub fn kind(&self) -> &'static str {
        match self {
            Value::Nil => "nil",
            Value::Bool(_) => "bool",
            Value::Int(_) => "int",
            Value::F32(_) => "float32",
            Value::F64(_) => "float64",
            Value::Str(_) => "str",
            Value::Bin(_) => "bin",
            Value::Array(_) => "array",
            Value::Map(_) => "map",
        }
    }

    pub fn as_f64(&self) -> Option<f64> {
        match self {
            Value::Int(i) => Some(*i as f64),
            Value::F32(f) => Some(*f as f64),
            Value::F64(f) => Some(*f),
            _ => None,
        }
    }
}

/// Encodes `v` with the smallest representation of every element.
pub fn encode(v: &Value) -> Vec<u8> {
    let mut out = Vec::new();
    encode_into(v, &mut out);
    out
}

fn encode_len(out: &mut Vec<u8>, len: usize, fix: Option<(u8, usize)>, codes: [u8; 3]) {
    match fix {
        Some((base, max)) if len <= max => out.push(base | len as u8),
        _ if len <= u8::MAX as usize && codes[0] != 0 => {
            out.push(codes[0]);
            out.push(len as u8);
        }
        _ if len <= u16::MAX as usize => {
            out.push(codes[1]);
            out.extend_from_slice(&(len as u16).to_be_bytes());
        }
        _ => {
            out.push(codes[2]);
            out.extend_from_slice(&(len as u32).to_be_bytes());
        }
    }
}

fn encode_int(i: i64, out: &mut Vec<u8>) {
    if (0..=0x7f).contains(&i) {
        out.push(i as u8);
    } else if (-32..0).contains(&i) {
        out.push(i as i8 as u8);
    } else if i >= 0 {
        // Non-negative values use the unsigned encodings, as msgpack-python does.
        if i <= u8::MAX as i64 {
            out.extend_from_slice(&[0xcc, i as u8]);
        } else if i <= u16::MAX as i64 {
            out.push(0xcd);
            out.extend_from_slice(&(i as u16).to_be_bytes());
        } else if i <= u32::MAX as i64 {
            out.push(0xce);
            out.extend_from_slice(&(i as u32).to_be_bytes());
        } else {
            out.push(0xcf);
            out.extend_from_slice(&(i as u64).to_be_bytes());
        }
    } else if i >= i8::MIN as i64 {
        out.extend_from_slice(&[0xd0, i as i8 as u8]);
    } else if i >= i16::MIN as i64 {
        out.push(0xd1);
        out.extend_from_slice(&(i as i16).to_be_bytes());
    } else if i >= i32::MIN as i64 {
        out.push(0xd2);
        out.extend_from_slice(&(i as i32).to_be_bytes());
    } else {
        out.push(0xd3);
        out.extend_from_slice(&i.to_be_bytes());
    }
}

fn encode_into(v: &Value, out: &mut Vec<u8>) {
    match v {
        Value::Nil => out.push(0xc0),
        Value::Bool(false) => out.push(0xc2),
        Value::Bool(true) => out.push(0xc3),
        Value::Int(i) => encode_int(*i, out),
        Value::F32(f) => {
            out.push(0xca);
            out.extend_from_slice(&f.to_be_bytes());
        }
        Value::F64(f) => {
            out.push(0xcb);
            out.extend_from_slice(&f.to_be_bytes());
        }
        Value::Str(s) => {
            encode_len(out, s.len(), Some((0xa0, 31)), [0xd9, 0xda, 0xdb]);
            out.extend_from_slice(s.as_bytes());
        }
        Value::Bin(b) => {
            encode_len(out, b.len(), None, [0xc4, 0xc5, 0xc6]);
            out.extend_from_slice(b);
        }
        Value::Array(items) => {
            encode_len(out, items.len(), Some((0x90, 15)), [0, 0xdc, 0xdd]);
            for item in items {
                encode_into(item, out);
            }
        }
        Value::Map(pairs) => {
            encode_len(out, pairs.len(), Some((0x80, 15)), [0, 0xde, 0xdf]);
            for (k, item) in pairs {
                encode_into(k, out);
                encode_into(item, out);
            }
        }
    }
}

/// Decodes exactly one value filling all of `data`.
pub fn decode(data: &[u8]) -> Result<Value, MsgpackError> {
    let mut pos = 0;
    let v = decode_at(data, &mut pos, 0)?;
    if pos != data.len() {
        return Err(MsgpackError::Trailing {
            at: pos,
            extra: data.len() - pos,
        });
    }
    Ok(v)
}

fn take<'a>(data: &'a [u8], pos: &mut usize, n: usize) -> Result<&'a [u8], MsgpackError> {
    if data.len() - *pos < n {
        return Err(MsgpackError::Truncated {
            at: data.len(),
            needed: n - (data.len() - *pos),
        });
    }
    let s = &data[*pos..*pos + n];
    *pos += n;
    Ok(s)
}

fn be(data: &[u8], pos: &mut usize, n: usize) -> Result<u64, MsgpackError> {
    Ok(take(data, pos, n)?
        .iter()
        .fold(0u64, |acc, b| (acc << 8) | *b as u64))
}

fn decode_at(data: &[u8], pos: &mut usize, depth: usize) -> Result<Value, MsgpackError> {
    if depth > MAX_DEPTH {
        return Err(MsgpackError::TooDeep(MAX_DEPTH));
    }
    let at = *pos;
    let b = take(data, pos, 1)?[0];
    let string = |bytes: &[u8]| {
        String::from_utf8(bytes.to_vec())
            .map(Value::Str)
            .map_err(|_| MsgpackError::BadUtf8 { at })
    };
    let array = |n: usize, pos: &mut usize| -> Result<Value, MsgpackError> {
        let mut items = Vec::with_capacity(n.min(4096));
        for _ in 0..n {
            items.push(decode_at(data, pos, depth + 1)?);
        }
        Ok(Value::Array(items))
    };
    let map = |n: usize, pos: &mut usize| -> Result<Value, MsgpackError> {
        let mut pairs = Vec::with_capacity(n.min(4096));
        for _ in 0..n {
            let k = decode_at(data, pos, depth + 1)?;
            let v = decode_at(data, pos, depth + 1)?;
            pairs.push((k, v));
        }
        Ok(Value::Map(pairs))
    };
    Ok(match b {
        0x00..=0x7f => Value::Int(b as i64),
        0x80..=0x8f => map((b & 0x0f) as usize, pos)?,
        0x90..=0x9f => array((b & 0x0f) as usize, pos)?,
        0xa0..=0xbf => string(take(data, pos, (b & 0x1f) as usize)?)?,
        0xc0 => Value::Nil,
        0xc2 => Value::Bool(false),
        0xc3 => Value::Bool(true),
        0xc4..=0xc6 => {
            let n = be(data, pos, 1 << (b - 0xc4))? as usize;
            Value::Bin(take(data, pos, n)?.to_vec())
        }
        0xca => Value::F32(f32::from_bits(be(data, pos, 4)? as u32)),
        0xcb => Value::F64(f64::from_bits(be(data, pos, 8)?)),
        0xcc..=0xcf => {
            let v = be(data, pos, 1 << (b - 0xcc))?;
            Value::Int(i64::try_from(v).map_err(|_| MsgpackError::IntOverflow { at, value: v })?)
        }
        0xd0 => Value::Int(be(data, pos, 1)? as u8 as i8 as i64),
        0xd1 => Value::Int(be(data, pos, 2)? as u16 as i16 as i64),
        0xd2 => Value::Int(be(data, pos, 4)? as u32 as i32 as i64),
        0xd3 => Value::Int(be(data, pos, 8)? as i64),
        0xd9..=0xdb => {
            let n = be(data, pos, 1 << (b - 0xd9))? as usize;
            string(take(data, pos, n)?)?
        }
        0xdc | 0xdd => {
            let n = be(data, pos, if b == 0xdc { 2 } else { 4 })? as usize;
            array(n, pos)?
        }
        0xde | 0xdf => {
            let n = be(data, pos, if b == 0xde { 2 } else { 4 })? as usize;
            map(n, pos)?
        }
        0xe0..=0xff => Value::Int(b as i8 as i64),
        // 0xc1 is never used; 0xc7-0xc9 and 0xd4-0xd8 are ext types, which the server never sends.
        _ => return Err(MsgpackError::Unsupported { at, byte: b }),
    })
}

/// msgpack-numpy's encoding of a 1-d little-endian float64 array, exactly as
/// `msgpack.packb(np.array(values))` writes it after `msgpack_numpy.patch()`: a 5-entry map with
/// bin keys `nd`, `type`, `kind`, `shape`, `data` in that order; `type` is the str `"<f8"`, `kind`
/// the empty bin, `shape` a 1-element array, `data` the raw bytes as bin.
pub fn ndarray_f64(values: &[f64]) -> Value {
    let data: Vec<u8> = values.iter().flat_map(|v| v.to_le_bytes()).collect();
    let key = |k: &str| Value::Bin(k.as_bytes().to_vec());
    Value::Map(vec![
        (key("nd"), Value::Bool(true)),
        (key("type"), Value::str("<f8")),
        (key("kind"), Value::Bin(Vec::new())),
        (
            key("shape"),
            Value::Array(vec![Value::Int(values.len() as i64)]),
        ),
        (key("data"), Value::Bin(data)),
    ])
}

/// A float vector from either a plain msgpack array of numbers or a msgpack-numpy 1-d array of
/// dtype `<f8`, `<f4`, `<i8` or `<i4` (the server sends numpy arrays; tools send lists).
pub fn to_f64_vec(v: &Value) -> Result<Vec<f64>, MsgpackError> {
    match v {
        Value::Array(items) => items
            .iter()
            .enumerate()
            .map(|(i, x)| {
                x.as_f64().ok_or_else(|| MsgpackError::Shape {
                    expected: "an array of numbers".into(),
                    got: format!("element {i} is {}", x.kind()),
                })
            })
            .collect(),
        Value::Map(_) if matches!(v.get("nd"), Some(Value::Bool(true))) => {
            let np = |m: &str| MsgpackError::Numpy(m.to_string());
            let ty = match v.get("type") {
                Some(Value::Str(s)) => s.clone(),
                Some(Value::Bin(b)) => String::from_utf8_lossy(b).into_owned(),
                _ => return Err(np("the ndarray has no `type` str")),
            };
            let shape = match v.get("shape") {
                Some(Value::Array(s)) => s.iter().map(Value::as_f64).collect::<Option<Vec<_>>>(),
                _ => None,
            }
            .ok_or_else(|| np("the ndarray has no integer `shape` array"))?;
            let Some(Value::Bin(data)) = v.get("data") else {
                return Err(np("the ndarray has no `data` bin"));
            };
            let count: f64 = shape.iter().product();
            let (width, read): (usize, fn(&[u8]) -> f64) = match ty.as_str() {
                "<f8" => (8, |b| f64::from_le_bytes(b.try_into().unwrap_or([0; 8]))),
                "<f4" => (4, |b| {
                    f32::from_le_bytes(b.try_into().unwrap_or([0; 4])) as f64
                }),
                "<i8" => (8, |b| {
                    i64::from_le_bytes(b.try_into().unwrap_or([0; 8])) as f64
                }),
                "<i4" => (4, |b| {
                    i32::from_le_bytes(b.try_into().unwrap_or([0; 4])) as f64
                }),
                other => return Err(np(&format!("unsupported dtype `{other}`"))),
            };
            if data.len() != count as usize * width {
                return Err(np(&format!(
                    "`data` has {} bytes; shape {:?} of `{ty}` needs {}",
                    data.len(),
                    shape,
                    count as usize * width
                )));
            }
            Ok(data.chunks_exact(width).map(read).collect())
        }
        other => Err(MsgpackError::Shape {
            expected: "an array or a msgpack-numpy ndarray".into(),
            got: other.kind().into(),
        }),
    }
}

/// A plain msgpack array of floats (what the client publishes for lists).
pub fn f64_array(values: &[f64]) -> Value {
    Value::Array(values.iter().map(|v| Value::F64(*v)).collect())
}
