//! Parsing one MCAP record with bounded allocation.
//!
//! `mcap::parse_record` (and the `mcap` crate's summary reader) allocate a
//! string's declared `u32` length before reading it, so a damaged length
//! prefix inside an otherwise small record makes them allocate up to
//! 4 GiB (found by `runlog/tests/fuzz.rs`). [`check_lengths`] walks the
//! record's layout (the MCAP specification's field list of every record
//! type with a length-prefixed field) and refuses any string, byte array or
//! map that does not fit in the record, with
//! [`McapError::RecordTooLarge`] naming the opcode and the declared length;
//! [`parse_record`] checks before it parses. Every reader of ours parses
//! through it.

use mcap::records::{op, ChunkHeader, Record};
use mcap::sans_io::{LinearReadEvent, LinearReader, LinearReaderOptions};
use mcap::McapError;

/// A field of a record's layout.
#[derive(Clone, Copy)]
enum Field {
    /// A fixed-size field of this many bytes.
    Fixed(usize),
    /// `u32` length, then that many bytes (strings, schema data).
    Bytes32,
    /// `u64` length, then that many bytes (chunk records, attachment data).
    Bytes64,
    /// `u32` byte length, then string pairs.
    StringMap,
    /// `u32` byte length, then fixed-size entries.
    FixedMap,
}

use Field::{Bytes32, Bytes64, Fixed, FixedMap, StringMap};

fn layout(opcode: u8) -> &'static [Field] {
    match opcode {
        op::HEADER => &[Bytes32, Bytes32],
        op::SCHEMA => &[Fixed(2), Bytes32, Bytes32, Bytes32],
        op::CHANNEL => &[Fixed(4), Bytes32, Bytes32, StringMap],
        op::CHUNK => &[Fixed(28), Bytes32, Bytes64],
        op::MESSAGE_INDEX => &[Fixed(2), FixedMap],
        op::CHUNK_INDEX => &[Fixed(32), FixedMap, Fixed(8), Bytes32, Fixed(16)],
        op::ATTACHMENT => &[Fixed(16), Bytes32, Bytes32, Bytes64],
        op::ATTACHMENT_INDEX => &[Fixed(40), Bytes32, Bytes32],
        op::STATISTICS => &[Fixed(42), FixedMap],
        op::METADATA => &[Bytes32, StringMap],
        op::METADATA_INDEX => &[Fixed(16), Bytes32],
        _ => &[],
    }
}

fn u32_at(body: &[u8], at: usize) -> Option<u64> {
    let bytes = body.get(at..at.checked_add(4)?)?;
    Some(u64::from(u32::from_le_bytes(bytes.try_into().ok()?)))
}

fn u64_at(body: &[u8], at: usize) -> Option<u64> {
    let bytes = body.get(at..at.checked_add(8)?)?;
    Some(u64::from_le_bytes(bytes.try_into().ok()?))
}

/// Skips a length-prefixed field at `at` whose prefix is `prefix` bytes
/// wide, ending no later than `end`; the position after it, `Ok(None)` if
/// the prefix itself is cut (the parser reports that), or the error if the
/// declared length does not fit.
fn skip(
    body: &[u8],
    at: usize,
    prefix: usize,
    end: usize,
    opcode: u8,
) -> Result<Option<usize>, McapError> {
    let len = match prefix {
        4 => u32_at(body, at),
        _ => u64_at(body, at),
    };
    let Some(len) = len else { return Ok(None) };
    let start = at + prefix;
    let available = end.saturating_sub(start) as u64;
    if len > available {
        return Err(McapError::RecordTooLarge { opcode, len });
    }
    // len <= available <= usize::MAX.
    Ok(Some(start + len as usize))
}

/// Checks that every length-prefixed field of the record `opcode` with
/// body `body` fits in the body (see the module docs). A body cut before a
/// prefix passes: the parser reports it as a short record.
pub fn check_lengths(opcode: u8, body: &[u8]) -> Result<(), McapError> {
    let end = body.len();
    let mut at = 0usize;
    for field in layout(opcode) {
        let next = match *field {
            Fixed(n) => Some(at + n),
            Bytes32 => skip(body, at, 4, end, opcode)?,
            Bytes64 => skip(body, at, 8, end, opcode)?,
            FixedMap => skip(body, at, 4, end, opcode)?,
            StringMap => {
                let Some(map_end) = skip(body, at, 4, end, opcode)? else {
                    return Ok(());
                };
                let mut p = at + 4;
                while p < map_end {
                    match skip(body, p, 4, map_end, opcode)? {
                        Some(q) => p = q,
                        None => break,
                    }
                }
                Some(map_end)
            }
        };
        match next {
            Some(n) if n <= end => at = n,
            _ => return Ok(()),
        }
    }
    Ok(())
}

/// Checks the records of an uncompressed chunk (`header` and its records
/// section `data`): every record's opcode and `u64` length, and then the
/// body that length declares, must fit in the records section. The `mcap`
/// crate's linear reader, descending into a chunk, reads a record running
/// past the chunk's end from the bytes after the chunk and then subtracts
/// its length from the records left (`compressed_remaining`), an integer
/// underflow (found by `runlog/tests/fuzz.rs`). A compressed chunk passes:
/// its decompressor is bounded by the chunk's sizes.
pub fn check_chunk_records(header: &ChunkHeader, data: &[u8]) -> Result<(), McapError> {
    if !header.compression.is_empty() {
        return Ok(());
    }
    let mut at = 0usize;
    while at < data.len() {
        let left = data.len() - at;
        let (Some(&opcode), Some(len)) = (data.get(at), u64_at(data, at + 1)) else {
            return Err(McapError::UnexpectedEoc);
        };
        // 9 <= left here (u64_at read 8 bytes after the opcode).
        if len > (left - 9) as u64 {
            return Err(McapError::RecordTooLarge { opcode, len });
        }
        // len <= left - 9 < usize::MAX.
        at += 9 + len as usize;
    }
    Ok(())
}

/// The largest record, and the largest decompressed chunk, the readers
/// accept in a file of `file_len` bytes: the file's length (what
/// [`crate::read::LogFile::events`], the summary reader and `recorder
/// recover` all use, so that no declared length makes them allocate more
/// than the file's size).
pub fn record_length_limit(file_len: u64) -> usize {
    usize::try_from(file_len).unwrap_or(usize::MAX)
}

/// The records of a chunk (`header` and its compressed `data`, possibly
/// cut short), decompressed and parsed with every record and the
/// decompressed size bounded by `limit` (see [`record_length_limit`]) and
/// every length prefix checked ([`parse_record`]); the chunk's CRC is
/// checked unless it is 0. The `mcap` crate's `ChunkReader` has no such
/// bound (a damaged record length inside a chunk made it allocate 35 PB).
pub fn chunk_records(header: &ChunkHeader, data: &[u8], limit: usize) -> ChunkRecords {
    let compression = header.compression.as_bytes();
    let mut body = Vec::with_capacity(40 + compression.len() + data.len());
    body.extend_from_slice(&header.message_start_time.to_le_bytes());
    body.extend_from_slice(&header.message_end_time.to_le_bytes());
    body.extend_from_slice(&header.uncompressed_size.to_le_bytes());
    body.extend_from_slice(&header.uncompressed_crc.to_le_bytes());
    body.extend_from_slice(&(compression.len() as u32).to_le_bytes());
    body.extend_from_slice(compression);
    body.extend_from_slice(&(data.len() as u64).to_le_bytes());
    body.extend_from_slice(data);
    let mut input = Vec::with_capacity(9 + body.len());
    input.push(op::CHUNK);
    input.extend_from_slice(&(body.len() as u64).to_le_bytes());
    input.extend_from_slice(&body);
    ChunkRecords {
        reader: LinearReader::new_with_options(
            LinearReaderOptions::default()
                .with_skip_start_magic(true)
                .with_skip_end_magic(true)
                .with_validate_chunk_crcs(true)
                .with_record_length_limit(limit),
        ),
        input,
        at: 0,
        done: false,
    }
}

/// Iterator over the records of a chunk; see [`chunk_records`].
pub struct ChunkRecords {
    reader: LinearReader,
    input: Vec<u8>,
    at: usize,
    done: bool,
}

impl std::fmt::Debug for ChunkRecords {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ChunkRecords")
            .field("at", &self.at)
            .field("len", &self.input.len())
            .finish_non_exhaustive()
    }
}

impl Iterator for ChunkRecords {
    type Item = Result<Record<'static>, McapError>;

    fn next(&mut self) -> Option<Self::Item> {
        while !self.done {
            match self.reader.next_event()? {
                Err(e) => {
                    self.done = true;
                    return Some(Err(e));
                }
                Ok(LinearReadEvent::ReadRequest(need)) => {
                    let n = need.min(self.input.len() - self.at);
                    self.reader
                        .insert(n)
                        .copy_from_slice(&self.input[self.at..self.at + n]);
                    self.reader.notify_read(n);
                    self.at += n;
                }
                Ok(LinearReadEvent::Record { opcode, data }) => {
                    let parsed = parse_record(opcode, data).map(Record::into_owned);
                    self.done = parsed.is_err();
                    return Some(parsed);
                }
            }
        }
        None
    }
}

/// `mcap::parse_record` after [`check_lengths`].
pub fn parse_record(opcode: u8, body: &[u8]) -> Result<Record<'_>, McapError> {
    check_lengths(opcode, body)?;
    mcap::parse_record(opcode, body)
}

/// Checks every record of the summary section of a finished file of `len`
/// bytes, read through `file`, with [`check_lengths`] (the `mcap` summary
/// reader parses them without this check). `Ok` if the file has no summary
/// section or its footer cannot be read (the summary reader reports that).
pub fn check_summary_lengths<F: std::io::Read + std::io::Seek>(
    file: &mut F,
    len: u64,
) -> Result<(), McapError> {
    // Footer record: opcode, u64 length (20), summary_start,
    // summary_offset_start, summary_crc; then the end magic.
    const FOOTER: u64 = 1 + 8 + 20;
    let magic = mcap::MAGIC.len() as u64;
    let Some(footer_at) = len.checked_sub(FOOTER + magic) else {
        return Ok(());
    };
    let mut footer = [0u8; FOOTER as usize];
    file.seek(std::io::SeekFrom::Start(footer_at))?;
    file.read_exact(&mut footer)?;
    let Some(summary_start) = u64_at(&footer, 9) else {
        return Ok(());
    };
    if footer[0] != op::FOOTER || summary_start == 0 || summary_start >= footer_at {
        return Ok(());
    }
    file.seek(std::io::SeekFrom::Start(summary_start))?;
    let mut at = summary_start;
    while at < footer_at {
        // A record header that does not fit before the footer: the summary
        // reader reports the damage.
        let Some(room) = (footer_at - at).checked_sub(9) else {
            return Ok(());
        };
        let mut head = [0u8; 9];
        file.read_exact(&mut head)?;
        let Some(body_len) = u64_at(&head, 1) else {
            return Ok(());
        };
        if body_len > room {
            return Err(McapError::RecordTooLarge {
                opcode: head[0],
                len: body_len,
            });
        }
        // body_len < len, the size of a file that exists.
        let mut body = vec![0u8; body_len as usize];
        file.read_exact(&mut body)?;
        check_lengths(head[0], &body)?;
        at += 9 + body_len;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    fn metadata(name_len: u32, name: &[u8]) -> Vec<u8> {
        let mut body = name_len.to_le_bytes().to_vec();
        body.extend_from_slice(name);
        body.extend_from_slice(&0u32.to_le_bytes()); // empty map
        body
    }

    #[test]
    fn a_string_longer_than_its_record_is_refused_before_parsing() {
        let ok = metadata(3, b"abc");
        assert!(parse_record(op::METADATA, &ok).is_ok());
        let bomb = metadata(858_993_459, b"abc");
        match parse_record(op::METADATA, &bomb) {
            Err(McapError::RecordTooLarge { opcode, len }) => {
                assert_eq!((opcode, len), (op::METADATA, 858_993_459));
            }
            other => panic!("{other:?}"),
        }
    }

    fn uncompressed(data: &[u8]) -> ChunkHeader {
        ChunkHeader {
            message_start_time: 0,
            message_end_time: 0,
            uncompressed_size: data.len() as u64,
            uncompressed_crc: 0,
            compression: String::new(),
            compressed_size: data.len() as u64,
        }
    }

    /// A chunk-internal record: opcode, declared length, body.
    fn inner(opcode: u8, len: u64, body: &[u8]) -> Vec<u8> {
        let mut r = vec![opcode];
        r.extend_from_slice(&len.to_le_bytes());
        r.extend_from_slice(body);
        r
    }

    #[test]
    fn chunk_records_must_end_within_the_chunk() {
        let mut ok = inner(op::MESSAGE, 3, b"abc");
        ok.extend(inner(op::MESSAGE, 0, b""));
        assert!(check_chunk_records(&uncompressed(&ok), &ok).is_ok());
        assert!(check_chunk_records(&uncompressed(&[]), &[]).is_ok());
        // The second record declares 4 bytes where 3 are left.
        let mut long = inner(op::MESSAGE, 3, b"abc");
        long.extend(inner(op::CHANNEL, 4, b"xyz"));
        match check_chunk_records(&uncompressed(&long), &long) {
            Err(McapError::RecordTooLarge { opcode, len }) => {
                assert_eq!((opcode, len), (op::CHANNEL, 4));
            }
            other => panic!("{other:?}"),
        }
        let huge = inner(op::MESSAGE, u64::MAX, b"");
        assert!(matches!(
            check_chunk_records(&uncompressed(&huge), &huge),
            Err(McapError::RecordTooLarge { .. })
        ));
        // A record header cut by the chunk's end.
        let mut cut = inner(op::MESSAGE, 1, b"a");
        cut.extend_from_slice(&[op::MESSAGE, 0, 0]);
        assert!(matches!(
            check_chunk_records(&uncompressed(&cut), &cut),
            Err(McapError::UnexpectedEoc)
        ));
        // Compressed chunks are the decompressor's to bound.
        let zstd = ChunkHeader {
            compression: "zstd".into(),
            ..uncompressed(&long)
        };
        assert!(check_chunk_records(&zstd, &long).is_ok());
    }

    #[test]
    fn map_entries_are_checked_within_the_map() {
        let mut body = 1u32.to_le_bytes().to_vec();
        body.push(b'm');
        let mut map = 0xffff_fff0u32.to_le_bytes().to_vec(); // key length
        map.extend_from_slice(b"k");
        body.extend_from_slice(&(map.len() as u32).to_le_bytes());
        body.extend_from_slice(&map);
        assert!(matches!(
            check_lengths(op::METADATA, &body),
            Err(McapError::RecordTooLarge { .. })
        ));
    }
}
