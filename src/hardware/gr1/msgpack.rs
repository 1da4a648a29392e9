//! MessagePack as the Fourier robot server speaks it, on `rmpv` (the rmp project's value-level
//! codec), plus msgpack-numpy's ndarray map, the one layout of its own.
//!
//! `rmpv` writes every value in its smallest representation, as Python's `msgpack.packb` does,
//! so our bytes equal the reference client's (golden and Python cross-check tests in
//! `tests/hardware_protocols.rs`). What this layer adds: the decoder's nesting limit, the rule
//! that a payload is exactly one value, UTF-8 strings, lookup by str or bin key (msgpack-numpy
//! keys its map with bins), and the ndarray layout.

pub use rmpv::Value;

#[derive(Debug, thiserror::Error)]
pub enum MsgpackError {
    /// Truncated input, a reserved type byte, or nesting deeper than [`MAX_DEPTH`].
    #[error("msgpack: cannot decode the value at byte {at}")]
    Decode {
        at: usize,
        #[source]
        source: rmpv::decode::Error,
    },
    #[error("msgpack: {extra} bytes left after the value ending at byte {at}")]
    Trailing { at: usize, extra: usize },
    #[error("msgpack: a string is not UTF-8 ({bytes} bytes)")]
    BadUtf8 { bytes: usize },
    #[error("msgpack-numpy: {0}")]
    Numpy(String),
    #[error("msgpack: expected {expected}, got {got}")]
    Shape { expected: String, got: String },
}

/// Equal when of the same kind at the same place: `rmpv`'s error holds an `io::Error`, which
/// has no equality, so decode errors compare by position and the decoder's reason.
impl PartialEq for MsgpackError {
    fn eq(&self, other: &Self) -> bool {
        use MsgpackError::*;
        match (self, other) {
            (Decode { at: a, source: s }, Decode { at: b, source: t }) => {
                a == b && s.to_string() == t.to_string()
            }
            (Trailing { at: a, extra: e }, Trailing { at: b, extra: f }) => a == b && e == f,
            (BadUtf8 { bytes: a }, BadUtf8 { bytes: b }) => a == b,
            (Numpy(a), Numpy(b)) => a == b,
            (
                Shape {
                    expected: a,
                    got: g,
                },
                Shape {
                    expected: b,
                    got: h,
                },
            ) => a == b && g == h,
            _ => false,
        }
    }
}

/// Nesting limit: the server's payloads are at most two levels deep; a hostile or corrupt packet
/// cannot recurse the decoder off the stack.
pub const MAX_DEPTH: usize = 32;

/// Encodes `v`, every element in its smallest representation.
pub fn encode(v: &Value) -> Vec<u8> {
    let mut out = Vec::new();
    rmpv::encode::write_value(&mut out, v).expect("writing into a Vec cannot fail");
    out
}

/// Decodes one value that spans the whole of `data`.
pub fn decode(data: &[u8]) -> Result<Value, MsgpackError> {
    let mut rest = data;
    let value =
        rmpv::decode::read_value_with_max_depth(&mut rest, MAX_DEPTH).map_err(|source| {
            MsgpackError::Decode {
                at: data.len() - rest.len(),
                source,
            }
        })?;
    let at = data.len() - rest.len();
    if !rest.is_empty() {
        return Err(MsgpackError::Trailing {
            at,
            extra: rest.len(),
        });
    }
    check_utf8(&value)?;
    Ok(value)
}

/// `rmpv` keeps a non-UTF-8 string as its bytes; the protocol has none, so it is an error.
fn check_utf8(v: &Value) -> Result<(), MsgpackError> {
    match v {
        Value::String(s) if s.as_str().is_none() => Err(MsgpackError::BadUtf8 {
            bytes: s.as_bytes().len(),
        }),
        Value::Array(items) => items.iter().try_for_each(check_utf8),
        Value::Map(pairs) => pairs
            .iter()
            .try_for_each(|(k, v)| check_utf8(k).and_then(|()| check_utf8(v))),
        _ => Ok(()),
    }
}

/// The value under `key` in a map whose keys are str or bin (msgpack-numpy uses bin keys).
pub fn get<'a>(map: &'a Value, key: &str) -> Option<&'a Value> {
    map.as_map()?
        .iter()
        .find_map(|(k, v)| (k.as_slice() == Some(key.as_bytes())).then_some(v))
}

/// A short name of the value's type, for error messages.
pub fn kind(v: &Value) -> &'static str {
    match v {
        Value::Nil => "nil",
        Value::Boolean(_) => "bool",
        Value::Integer(_) => "int",
        Value::F32(_) => "float32",
        Value::F64(_) => "float64",
        Value::String(_) => "str",
        Value::Binary(_) => "bin",
        Value::Array(_) => "array",
        Value::Map(_) => "map",
        Value::Ext(..) => "ext",
    }
}

/// msgpack-numpy's encoding of a 1-d little-endian float64 array, exactly as
/// `msgpack.packb(np.array(values))` writes it after `msgpack_numpy.patch()`: a 5-entry map with
/// bin keys `nd`, `type`, `kind`, `shape`, `data` in that order; `type` is the str `"<f8"`, `kind`
/// the empty bin, `shape` a 1-element array, `data` the raw bytes as bin.
pub fn ndarray_f64(values: &[f64]) -> Value {
    let data: Vec<u8> = values.iter().flat_map(|v| v.to_le_bytes()).collect();
    let key = |k: &str| Value::Binary(k.as_bytes().to_vec());
    Value::Map(vec![
        (key("nd"), Value::Boolean(true)),
        (key("type"), Value::from("<f8")),
        (key("kind"), Value::Binary(Vec::new())),
        (
            key("shape"),
            Value::Array(vec![Value::from(values.len() as u64)]),
        ),
        (key("data"), Value::Binary(data)),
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
                    got: format!("element {i} is {}", kind(x)),
                })
            })
            .collect(),
        Value::Map(_) if matches!(get(v, "nd"), Some(Value::Boolean(true))) => {
            let np = |m: &str| MsgpackError::Numpy(m.to_string());
            let ty = match get(v, "type").and_then(Value::as_slice) {
                Some(b) => String::from_utf8_lossy(b).into_owned(),
                None => return Err(np("the ndarray has no `type` str")),
            };
            let shape = match get(v, "shape") {
                Some(Value::Array(s)) => s.iter().map(Value::as_f64).collect::<Option<Vec<_>>>(),
                _ => None,
            }
            .ok_or_else(|| np("the ndarray has no integer `shape` array"))?;
            let Some(Value::Binary(data)) = get(v, "data") else {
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
            got: kind(other).into(),
        }),
    }
}

/// A plain msgpack array of floats (what the client publishes for lists).
pub fn f64_array(values: &[f64]) -> Value {
    Value::Array(values.iter().map(|&v| Value::F64(v)).collect())
}
