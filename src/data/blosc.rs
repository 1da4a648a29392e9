//! Blosc1 chunks (format version 2), the compressor iDP3's replay buffers use
//! (`zarr.Blosc(cname='zstd', clevel=3, shuffle=1)`), written and read without linking c-blosc.
//!
//! Only what those stores need is implemented: zstd inside, byte shuffle or none, and the
//! "memcpyed" form c-blosc falls back to for tiny or incompressible buffers. Everything else a
//! Blosc chunk can hold (bit shuffle, blosclz, lz4, snappy, zlib, Blosc2 chunks) is refused with an
//! error that names it, so a store from another writer fails loudly rather than decoding to noise.
//!
//! A chunk, as c-blosc 1.x writes it (`README_CHUNK_FORMAT.rst`; all integers little-endian):
//!
//! ```text
//! 0 version (2) | 1 versionlz (1 for zstd) | 2 flags | 3 typesize
//! 4..8 nbytes (uncompressed) | 8..12 blocksize | 12..16 cbytes (whole chunk, header included)
//! memcpyed (flags & 0x02): the nbytes raw bytes follow the header, nothing else.
//! otherwise: nblocks = ceil(nbytes / blocksize) i32 block starts (offsets from the chunk start),
//!            then per block one stream per split: i32 csize + csize bytes; csize equal to the
//!            stream's uncompressed size means the bytes are stored raw.
//! flags: 0x01 byte shuffle, 0x02 memcpyed, 0x04 bit shuffle, 0x08 reserved (must be 0),
//!        0x10 "don't split", bits 5..8 compressor (0 blosclz, 1 lz4/lz4hc, 2 snappy, 3 zlib, 4 zstd).
//! ```
//!
//! A block is split into `typesize` streams (one per shuffled byte plane) unless the "don't split"
//! flag is set, the block is the short last one, `typesize > 16`, or the block has fewer than 128
//! elements; c-blosc never splits zstd blocks, and neither does the encoder here.

use rayon::prelude::*;

/// Bytes in the Blosc1 header, and the most a chunk can grow over its input.
pub const HEADER_LEN: usize = 16;
/// The chunk format version c-blosc 1.x writes; version 1 chunks share the layout and are read too.
pub const FORMAT_VERSION: u8 = 2;
/// c-blosc's `BLOSC_ZSTD_VERSION_FORMAT`, written in byte 1 of a zstd chunk.
pub const ZSTD_VERSION_FORMAT: u8 = 1;
/// Compressor code of zstd in the flags' top three bits.
pub const ZSTD_CODE: u8 = 4;
/// Largest input c-blosc accepts (`INT_MAX - BLOSC_MAX_OVERHEAD`): sizes are stored as i32.
pub const MAX_BUFFER_SIZE: usize = i32::MAX as usize - HEADER_LEN;

const FLAG_SHUFFLE: u8 = 0x01;
const FLAG_MEMCPYED: u8 = 0x02;
const FLAG_BITSHUFFLE: u8 = 0x04;
const FLAG_RESERVED: u8 = 0x08;
const FLAG_DONT_SPLIT: u8 = 0x10;
/// c-blosc compresses buffers smaller than this as a plain copy, and splits no block with
/// fewer elements than this.
const MIN_BUFFER_SIZE: usize = 128;
const MAX_SPLITS: usize = 16;
const MAX_TYPESIZE: usize = 255;
/// `BLOSC_MAX_BLOCKSIZE`: c-blosc needs three block-sized temporaries that fit an int.
const MAX_BLOCKSIZE: usize = (i32::MAX as usize - MAX_TYPESIZE * 4) / 3;
const L1: usize = 32 * 1024;

/// What went wrong reading or writing a Blosc chunk; each variant names the offending part.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum BloscError {
    #[error("blosc chunk is {len} bytes, shorter than the {HEADER_LEN}-byte header")]
    TooShort { len: usize },
    #[error("blosc chunk format version {version} is not supported (Blosc1 versions 1 and 2 are; 3 and up are Blosc2 chunks)")]
    UnsupportedVersion { version: u8 },
    #[error(
        "blosc chunk flags {flags:#04x} set the reserved bit 0x08 (not a Blosc1 chunk, or corrupt)"
    )]
    ReservedFlag { flags: u8 },
    #[error("blosc chunk is compressed with {codec}: only zstd (and uncompressed, memcpyed chunks) can be read")]
    UnsupportedCodec { codec: String },
    #[error("blosc chunk compressed with {codec} has codec format version {version}, {expected} expected")]
    UnsupportedCodecVersion {
        codec: String,
        version: u8,
        expected: u8,
    },
    #[error("blosc chunk uses the bit-shuffle filter, which is not supported (byte shuffle and no shuffle are)")]
    BitShuffle,
    #[error("blosc header field {field} is {value}: {why}")]
    BadHeader {
        field: &'static str,
        value: u64,
        why: String,
    },
    #[error("blosc chunk holds {actual} bytes uncompressed, {expected} expected")]
    UnexpectedSize { expected: usize, actual: usize },
    #[error("blosc block {block}: {message}")]
    BadBlock { block: usize, message: String },
    #[error("zstd failed in blosc block {block}: {message}")]
    Zstd { block: usize, message: String },
    #[error("cannot blosc-compress: {message}")]
    InvalidInput { message: String },
}

/// The shuffle filters the encoder applies (bit shuffle is read-refused, so not offered).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum Shuffle {
    /// Bytes as they are.
    None,
    /// Byte planes: all first bytes of the block's elements, then all second bytes, ... Floats
    /// whose exponents vary slowly compress far better this way (numcodecs' `SHUFFLE`).
    #[default]
    Byte,
}

impl Shuffle {
    /// The numcodecs / zarr `.zarray` code: 0 no shuffle, 1 byte shuffle.
    pub fn code(self) -> u8 {
        match self {
            Shuffle::None => 0,
            Shuffle::Byte => 1,
        }
    }
}

/// Encoder settings, mirroring numcodecs' `Blosc(cname='zstd', clevel, shuffle, blocksize)`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct BloscOptions {
    /// 0 (plain copy) to 9. Mapped to a zstd level as c-blosc does: `2*clevel-1` below 8,
    /// 8 is zstd's maximum minus 2, 9 its maximum; so clevel 3 is zstd level 5.
    pub clevel: u8,
    pub shuffle: Shuffle,
    /// Bytes per block; 0 picks c-blosc's automatic size (128 KiB for zstd at clevel 3).
    pub blocksize: usize,
}

impl Default for BloscOptions {
    /// iDP3's setting: zstd, clevel 3, byte shuffle, automatic blocks.
    fn default() -> Self {
        BloscOptions {
            clevel: 3,
            shuffle: Shuffle::Byte,
            blocksize: 0,
        }
    }
}

/// The 16-byte Blosc1 header, as stored.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ChunkHeader {
    pub version: u8,
    pub versionlz: u8,
    pub flags: u8,
    pub typesize: u8,
    pub nbytes: u32,
    pub blocksize: u32,
    pub cbytes: u32,
}

impl ChunkHeader {
    /// Reads the header fields without judging them (see [`decompress`] for the checks).
    pub fn parse(chunk: &[u8]) -> Result<Self, BloscError> {
        if chunk.len() < HEADER_LEN {
            return Err(BloscError::TooShort { len: chunk.len() });
        }
        Ok(ChunkHeader {
            version: chunk[0],
            versionlz: chunk[1],
            flags: chunk[2],
            typesize: chunk[3],
            nbytes: le_u32(chunk, 4),
            blocksize: le_u32(chunk, 8),
            cbytes: le_u32(chunk, 12),
        })
    }

    fn to_bytes(self) -> [u8; HEADER_LEN] {
        let mut h = [0u8; HEADER_LEN];
        h[0] = self.version;
        h[1] = self.versionlz;
        h[2] = self.flags;
        h[3] = self.typesize;
        h[4..8].copy_from_slice(&self.nbytes.to_le_bytes());
        h[8..12].copy_from_slice(&self.blocksize.to_le_bytes());
        h[12..16].copy_from_slice(&self.cbytes.to_le_bytes());
        h
    }

    /// Whether the payload is the raw input (no block table, no codec).
    pub fn memcpyed(&self) -> bool {
        self.flags & FLAG_MEMCPYED != 0
    }

    /// The compressor's name, from the flags' top bits.
    pub fn codec(&self) -> &'static str {
        codec_name(self.flags >> 5)
    }
}

fn codec_name(code: u8) -> &'static str {
    match code {
        0 => "blosclz",
        1 => "lz4/lz4hc",
        2 => "snappy",
        3 => "zlib",
        4 => "zstd",
        _ => "an unknown codec",
    }
}

fn le_u32(b: &[u8], at: usize) -> u32 {
    u32::from_le_bytes([b[at], b[at + 1], b[at + 2], b[at + 3]])
}

/// c-blosc's zstd level for a Blosc clevel (`zstd_wrap_compress`).
fn zstd_level(clevel: u8) -> i32 {
    let max = zstd::zstd_safe::max_c_level();
    match clevel {
        8 => max - 2,
        c if c < 8 => 2 * i32::from(c) - 1,
        _ => max,
    }
}

/// c-blosc's automatic block size for zstd, which it never splits (`compute_blocksize`).
fn auto_blocksize(clevel: u8, typesize: usize, nbytes: usize, forced: usize) -> usize {
    if nbytes < typesize {
        return 1;
    }
    let mut bs = nbytes;
    if forced > 0 {
        bs = forced.clamp(MIN_BUFFER_SIZE, MAX_BLOCKSIZE);
    } else if nbytes >= L1 {
        // zstd is a "high compression ratio" codec: c-blosc doubles its blocks.
        bs = L1 * 2;
        bs = match clevel {
            0 => bs / 4,
            1 => bs / 2,
            2 => bs,
            3 => bs * 2,
            4 | 5 => bs * 4,
            6..=8 => bs * 8,
            _ => bs * 16,
        };
    }
    bs = bs.min(nbytes);
    if bs > typesize {
        bs = bs / typesize * typesize;
    }
    bs
}

fn shuffle_block(typesize: usize, src: &[u8], dest: &mut [u8]) {
    let n = src.len() / typesize;
    for (j, plane) in dest[..n * typesize].chunks_exact_mut(n.max(1)).enumerate() {
        for (i, d) in plane.iter_mut().enumerate() {
            *d = src[i * typesize + j];
        }
    }
    // Trailing bytes that make no whole element stay where they are, as in c-blosc.
    dest[n * typesize..].copy_from_slice(&src[n * typesize..]);
}

fn unshuffle_block(typesize: usize, src: &[u8], dest: &mut [u8]) {
    let n = src.len() / typesize;
    for (i, elem) in dest[..n * typesize].chunks_exact_mut(typesize).enumerate() {
        for (j, d) in elem.iter_mut().enumerate() {
            *d = src[j * n + i];
        }
    }
    dest[n * typesize..].copy_from_slice(&src[n * typesize..]);
}

/// Whether a block of `bsize` bytes is stored as `typesize` split streams (c-blosc's reading rule,
/// which also covers chunks written before the "don't split" flag existed).
fn splits(flags: u8, typesize: usize, bsize: usize, leftover: bool) -> usize {
    if flags & FLAG_DONT_SPLIT == 0
        && typesize <= MAX_SPLITS
        && bsize / typesize >= MIN_BUFFER_SIZE
        && !leftover
    {
        typesize
    } else {
        1
    }
}

/// Compresses `data` (elements of `typesize` bytes) into one Blosc1 chunk with zstd inside, as
/// numcodecs' `Blosc(cname='zstd', ...)` would, so that c-blosc and zarr-python read it.
///
/// Blocks are compressed in parallel. A block stream that zstd cannot shrink is stored raw, and a
/// chunk that would outgrow `data.len() + 16` bytes (random bytes) is written memcpyed, which is
/// what c-blosc does under numcodecs' output-size limit.
pub fn compress(data: &[u8], typesize: usize, opts: &BloscOptions) -> Result<Vec<u8>, BloscError> {
    if typesize == 0 {
        return Err(BloscError::InvalidInput {
            message: "typesize 0".into(),
        });
    }
    if opts.clevel > 9 {
        return Err(BloscError::InvalidInput {
            message: format!("clevel {} (0 to 9)", opts.clevel),
        });
    }
    if data.len() > MAX_BUFFER_SIZE {
        return Err(BloscError::InvalidInput {
            message: format!(
                "{} bytes exceed Blosc's {MAX_BUFFER_SIZE}-byte buffer limit (use smaller chunks)",
                data.len()
            ),
        });
    }
    // c-blosc treats elements wider than 255 bytes as a byte stream.
    let typesize = if typesize > MAX_TYPESIZE { 1 } else { typesize };
    let nbytes = data.len();
    let blocksize = auto_blocksize(opts.clevel, typesize, nbytes, opts.blocksize);
    let mut flags = FLAG_DONT_SPLIT | (ZSTD_CODE << 5);
    if opts.shuffle == Shuffle::Byte {
        flags |= FLAG_SHUFFLE;
    }
    let mut header = ChunkHeader {
        version: FORMAT_VERSION,
        versionlz: ZSTD_VERSION_FORMAT,
        flags,
        typesize: typesize as u8,
        nbytes: nbytes as u32,
        blocksize: blocksize as u32,
        cbytes: 0,
    };
    let memcpyed = |mut header: ChunkHeader| {
        header.flags |= FLAG_MEMCPYED;
        header.cbytes = (HEADER_LEN + nbytes) as u32;
        let mut out = Vec::with_capacity(HEADER_LEN + nbytes);
        out.extend_from_slice(&header.to_bytes());
        out.extend_from_slice(data);
        out
    };
    if opts.clevel == 0 || nbytes < MIN_BUFFER_SIZE {
        return Ok(memcpyed(header));
    }
    let level = zstd_level(opts.clevel);
    let shuffle = opts.shuffle == Shuffle::Byte && typesize > 1;
    // One stream per block (the "don't split" flag is set): i32 csize, then the bytes.
    let streams: Vec<Vec<u8>> = data
        .par_chunks(blocksize)
        .enumerate()
        .map_init(
            || zstd::bulk::Compressor::new(level),
            |comp, (b, block)| -> Result<Vec<u8>, BloscError> {
                let comp = comp.as_mut().map_err(|e| BloscError::Zstd {
                    block: b,
                    message: e.to_string(),
                })?;
                let mut shuffled;
                let src = if shuffle {
                    shuffled = vec![0u8; block.len()];
                    shuffle_block(typesize, block, &mut shuffled);
                    &shuffled[..]
                } else {
                    block
                };
                let packed = comp.compress(src).map_err(|e| BloscError::Zstd {
                    block: b,
                    message: e.to_string(),
                })?;
                // A stream as long as its input reads as raw, so anything not shorter is stored raw.
                let body = if packed.len() < src.len() {
                    &packed[..]
                } else {
                    src
                };
                let mut s = Vec::with_capacity(4 + body.len());
                s.extend_from_slice(&(body.len() as u32).to_le_bytes());
                s.extend_from_slice(body);
                Ok(s)
            },
        )
        .collect::<Result<_, _>>()?;
    let table = HEADER_LEN + 4 * streams.len();
    let total = table + streams.iter().map(Vec::len).sum::<usize>();
    if total > HEADER_LEN + nbytes {
        return Ok(memcpyed(header));
    }
    header.cbytes = total as u32;
    let mut out = Vec::with_capacity(total);
    out.extend_from_slice(&header.to_bytes());
    let mut start = table;
    for s in &streams {
        out.extend_from_slice(&(start as u32).to_le_bytes());
        start += s.len();
    }
    for s in &streams {
        out.extend_from_slice(s);
    }
    Ok(out)
}

/// Decompresses a chunk that must hold exactly `expected` bytes (a zarr chunk's size is known);
/// checked before anything is allocated, so a corrupt size cannot request gigabytes.
pub fn decompress_expecting(chunk: &[u8], expected: usize) -> Result<Vec<u8>, BloscError> {
    let h = ChunkHeader::parse(chunk)?;
    if h.nbytes as usize != expected {
        return Err(BloscError::UnexpectedSize {
            expected,
            actual: h.nbytes as usize,
        });
    }
    decompress(chunk)
}

/// Decompresses one Blosc1 chunk as written by c-blosc 1.x / numcodecs with zstd (or memcpyed).
///
/// Every offset and size is checked against the chunk before use: malformed bytes give a
/// [`BloscError`] naming the field or block, never a panic.
pub fn decompress(chunk: &[u8]) -> Result<Vec<u8>, BloscError> {
    let h = ChunkHeader::parse(chunk)?;
    let bad =
        |field: &'static str, value: u64, why: String| BloscError::BadHeader { field, value, why };
    if h.version != 1 && h.version != FORMAT_VERSION {
        return Err(BloscError::UnsupportedVersion { version: h.version });
    }
    if h.flags & FLAG_RESERVED != 0 {
        return Err(BloscError::ReservedFlag { flags: h.flags });
    }
    let cbytes = h.cbytes as usize;
    if cbytes != chunk.len() {
        return Err(bad(
            "cbytes",
            cbytes as u64,
            format!("the chunk has {} bytes (truncated or padded)", chunk.len()),
        ));
    }
    let nbytes = h.nbytes as usize;
    if nbytes > MAX_BUFFER_SIZE {
        return Err(bad(
            "nbytes",
            nbytes as u64,
            format!("more than Blosc's {MAX_BUFFER_SIZE}-byte limit"),
        ));
    }
    if nbytes == 0 {
        return Ok(Vec::new());
    }
    if h.memcpyed() {
        // A plain copy: no codec, no filter, regardless of what the other flags say.
        if cbytes != HEADER_LEN + nbytes {
            return Err(bad(
                "cbytes",
                cbytes as u64,
                format!(
                    "a memcpyed chunk of {nbytes} bytes must be {} bytes",
                    HEADER_LEN + nbytes
                ),
            ));
        }
        return Ok(chunk[HEADER_LEN..].to_vec());
    }
    let code = h.flags >> 5;
    if code != ZSTD_CODE {
        return Err(BloscError::UnsupportedCodec {
            codec: codec_name(code).to_string() + &format!(" (code {code})"),
        });
    }
    if h.versionlz != ZSTD_VERSION_FORMAT {
        return Err(BloscError::UnsupportedCodecVersion {
            codec: "zstd".into(),
            version: h.versionlz,
            expected: ZSTD_VERSION_FORMAT,
        });
    }
    let typesize = h.typesize as usize;
    if typesize == 0 {
        return Err(bad("typesize", 0, "must be at least 1".into()));
    }
    let blocksize = h.blocksize as usize;
    if blocksize == 0 || blocksize > MAX_BLOCKSIZE {
        return Err(bad(
            "blocksize",
            blocksize as u64,
            format!("must be 1 to {MAX_BLOCKSIZE}"),
        ));
    }
    let shuffle = h.flags & FLAG_SHUFFLE != 0 && typesize > 1;
    if h.flags & FLAG_BITSHUFFLE != 0 && blocksize >= typesize {
        return Err(BloscError::BitShuffle);
    }
    let nblocks = nbytes.div_ceil(blocksize);
    let leftover = nbytes % blocksize;
    if nblocks > (cbytes - HEADER_LEN) / 4 {
        return Err(bad(
            "nbytes",
            nbytes as u64,
            format!(
                "{nblocks} blocks of {blocksize} bytes need a block table longer than the {cbytes}-byte chunk"
            ),
        ));
    }
    let mut out = vec![0u8; nbytes];
    out.par_chunks_mut(blocksize)
        .enumerate()
        .try_for_each_init(
            || zstd::bulk::Decompressor::new().map_err(|e| e.to_string()),
            |dec, (b, dest)| -> Result<(), BloscError> {
                let dec = dec.as_mut().map_err(|e| BloscError::Zstd {
                    block: b,
                    message: e.clone(),
                })?;
                let bad_block = |message: String| BloscError::BadBlock { block: b, message };
                let last = b == nblocks - 1 && leftover > 0;
                let bsize = dest.len();
                let nsplits = splits(h.flags, typesize, bsize, last);
                if bsize % nsplits != 0 {
                    return Err(bad_block(format!(
                        "{bsize} bytes do not split into {nsplits} streams"
                    )));
                }
                let neblock = bsize / nsplits;
                let mut offset = le_u32(chunk, HEADER_LEN + 4 * b) as usize;
                let mut fill = |target: &mut [u8]| -> Result<(), BloscError> {
                    for (s, part) in target.chunks_exact_mut(neblock).enumerate() {
                        if offset < HEADER_LEN || offset > cbytes.saturating_sub(4) {
                            return Err(bad_block(format!(
                                "stream {s} starts at {offset}, outside the {cbytes}-byte chunk"
                            )));
                        }
                        let csize = le_u32(chunk, offset) as usize;
                        offset += 4;
                        if csize > cbytes - offset {
                            return Err(bad_block(format!(
                                "stream {s} of {csize} bytes at {offset} runs past the {cbytes}-byte chunk"
                            )));
                        }
                        let src = &chunk[offset..offset + csize];
                        if csize == neblock {
                            // c-blosc's marker for a stream stored raw.
                            part.copy_from_slice(src);
                        } else {
                            let n = dec.decompress_to_buffer(src, part).map_err(|e| {
                                BloscError::Zstd {
                                    block: b,
                                    message: format!("stream {s}: {e}"),
                                }
                            })?;
                            if n != neblock {
                                return Err(bad_block(format!(
                                    "stream {s} decompressed to {n} bytes, {neblock} expected"
                                )));
                            }
                        }
                        offset += csize;
                    }
                    Ok(())
                };
                if shuffle {
                    let mut tmp = vec![0u8; bsize];
                    fill(&mut tmp)?;
                    unshuffle_block(typesize, &tmp, dest);
                } else {
                    fill(dest)?;
                }
                Ok(())
            },
        )?;
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shuffle_inverts_with_trailing_bytes() {
        let src: Vec<u8> = (0..23).collect();
        let mut s = vec![0; 23];
        let mut back = vec![0; 23];
        shuffle_block(4, &src, &mut s);
        assert_eq!(&s[..6], &[0, 4, 8, 12, 16, 1]);
        assert_eq!(&s[20..], &[20, 21, 22]);
        unshuffle_block(4, &s, &mut back);
        assert_eq!(back, src);
    }

    #[test]
    fn block_sizes_follow_c_blosc() {
        // numcodecs writes 131072-byte blocks for zstd clevel 3 on large f32 buffers.
        assert_eq!(auto_blocksize(3, 4, 1_200_000, 0), 131072);
        assert_eq!(auto_blocksize(3, 4, 800, 0), 800);
        assert_eq!(auto_blocksize(3, 6, 1001, 0), 996);
        assert_eq!(zstd_level(3), 5);
    }
}
