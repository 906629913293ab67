//! Reads an MCAP file front to back, one record or chunk in memory at a time. When the file
//! has a summary, its chunk indexes tell which channels each chunk holds, and chunks without a
//! wanted channel are skipped without being read or decompressed.
//!
//! Every length in the file is checked against what is left before anything is allocated, so
//! a truncated or corrupt file is an error naming the byte, never a panic or a huge buffer.

use super::{op, Channel, ChunkIndex, Message, Schema, MAGIC};
use crate::error::{Error, IoContext, Result};
use std::collections::{BTreeMap, HashMap, HashSet};
use std::fs::File;
use std::io::{BufReader, Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};

/// Chunks larger than this once decompressed are refused (writers use 1–8 MiB).
const MAX_CHUNK: u64 = 1 << 30;

/// A record a reader hands out.
#[derive(Clone, Debug, PartialEq)]
pub enum Record {
    Schema(Schema),
    Channel(Channel),
    Message(Message),
}

/// The summary section: everything needed to pick topics without reading the data.
#[derive(Clone, Debug, Default)]
pub struct Summary {
    pub schemas: BTreeMap<u16, Schema>,
    pub channels: BTreeMap<u16, Channel>,
    pub chunk_indexes: Vec<ChunkIndex>,
    /// Messages per channel, from the statistics record when there is one.
    pub message_counts: Option<BTreeMap<u16, u64>>,
}

/// A cursor over a record's content; errors say which field ran out.
struct Fields<'a> {
    b: &'a [u8],
    pos: usize,
}

impl<'a> Fields<'a> {
    fn new(b: &'a [u8]) -> Self {
        Fields { b, pos: 0 }
    }

    fn take(&mut self, n: u64, what: &str) -> std::result::Result<&'a [u8], String> {
        let left = (self.b.len() - self.pos) as u64;
        if n > left {
            return Err(format!(
                "{what}: needs {n} bytes, the record has {left} left"
            ));
        }
        let out = &self.b[self.pos..self.pos + n as usize];
        self.pos += n as usize;
        Ok(out)
    }

    fn u8(&mut self, what: &str) -> std::result::Result<u8, String> {
        Ok(self.take(1, what)?[0])
    }

    fn u16(&mut self, what: &str) -> std::result::Result<u16, String> {
        Ok(u16::from_le_bytes(self.take(2, what)?.try_into().unwrap()))
    }

    fn u32(&mut self, what: &str) -> std::result::Result<u32, String> {
        Ok(u32::from_le_bytes(self.take(4, what)?.try_into().unwrap()))
    }

    fn u64(&mut self, what: &str) -> std::result::Result<u64, String> {
        Ok(u64::from_le_bytes(self.take(8, what)?.try_into().unwrap()))
    }

    fn string(&mut self, what: &str) -> std::result::Result<String, String> {
        let n = self.u32(what)?;
        let bytes = self.take(n as u64, what)?;
        String::from_utf8(bytes.to_vec()).map_err(|_| format!("{what}: not UTF-8"))
    }

    /// A u32-length-prefixed byte field (also how maps and arrays are framed).
    fn bytes32(&mut self, what: &str) -> std::result::Result<&'a [u8], String> {
        let n = self.u32(what)?;
        self.take(n as u64, what)
    }

    fn rest(&mut self) -> &'a [u8] {
        let out = &self.b[self.pos..];
        self.pos = self.b.len();
        out
    }

    fn done(&self) -> bool {
        self.pos == self.b.len()
    }
}

fn parse_schema(b: &[u8]) -> std::result::Result<Schema, String> {
    let mut f = Fields::new(b);
    Ok(Schema {
        id: f.u16("schema id")?,
        name: f.string("schema name")?,
        encoding: f.string("schema encoding")?,
        data: f.bytes32("schema data")?.to_vec(),
    })
}

fn parse_channel(b: &[u8]) -> std::result::Result<Channel, String> {
    let mut f = Fields::new(b);
    let channel = Channel {
        id: f.u16("channel id")?,
        schema_id: f.u16("channel schema id")?,
        topic: f.string("channel topic")?,
        message_encoding: f.string("channel message encoding")?,
    };
    f.bytes32("channel metadata")?;
    Ok(channel)
}

fn parse_message(b: &[u8]) -> std::result::Result<Message, String> {
    let mut f = Fields::new(b);
    Ok(Message {
        channel: f.u16("message channel id")?,
        sequence: f.u32("message sequence")?,
        log_time: f.u64("message log time")?,
        publish_time: f.u64("message publish time")?,
        data: f.rest().to_vec(),
    })
}

fn parse_u16_u64_map(b: &[u8], what: &str) -> std::result::Result<Vec<(u16, u64)>, String> {
    let mut f = Fields::new(b);
    let mut out = vec![];
    while !f.done() {
        out.push((f.u16(what)?, f.u64(what)?));
    }
    Ok(out)
}

fn parse_chunk_index(b: &[u8]) -> std::result::Result<ChunkIndex, String> {
    let mut f = Fields::new(b);
    Ok(ChunkIndex {
        message_start_time: f.u64("chunk index start time")?,
        message_end_time: f.u64("chunk index end time")?,
        chunk_start_offset: f.u64("chunk index offset")?,
        chunk_length: f.u64("chunk index length")?,
        message_index_offsets: parse_u16_u64_map(
            f.bytes32("chunk index message index offsets")?,
            "chunk index message index offsets",
        )?,
        message_index_length: f.u64("chunk index message index length")?,
        compression: f.string("chunk index compression")?,
        compressed_size: f.u64("chunk index compressed size")?,
        uncompressed_size: f.u64("chunk index uncompressed size")?,
    })
}

fn parse_statistics(b: &[u8]) -> std::result::Result<BTreeMap<u16, u64>, String> {
    let mut f = Fields::new(b);
    f.take(8 + 2 + 4 * 4 + 8 + 8, "statistics")?;
    Ok(parse_u16_u64_map(
        f.bytes32("statistics channel message counts")?,
        "statistics channel message counts",
    )?
    .into_iter()
    .collect())
}

/// Reads all of `source` expecting exactly `size` bytes.
fn read_exactly(mut source: impl Read, size: u64) -> std::result::Result<Vec<u8>, String> {
    let mut out = Vec::with_capacity(size.min(64 << 20) as usize);
    (&mut source)
        .take(size + 1)
        .read_to_end(&mut out)
        .map_err(|e| e.to_string())?;
    if out.len() as u64 != size {
        return Err(format!(
            "decompressed to {} bytes, the chunk says {size}",
            out.len()
        ));
    }
    Ok(out)
}

fn decompress(compression: &str, data: &[u8], size: u64) -> std::result::Result<Vec<u8>, String> {
    match compression {
        "" => read_exactly(data, size),
        "lz4" => read_exactly(lz4_flex::frame::FrameDecoder::new(data), size),
        "zstd" => {
            let mut out = vec![];
            let mut source = data;
            while !source.is_empty() && (out.len() as u64) <= size {
                let decoder = ruzstd::decoding::StreamingDecoder::new(&mut source)
                    .map_err(|e| format!("zstd: {e}"))?;
                let left = size + 1 - out.len() as u64;
                decoder
                    .take(left)
                    .read_to_end(&mut out)
                    .map_err(|e| format!("zstd: {e}"))?;
            }
            if out.len() as u64 != size {
                return Err(format!(
                    "decompressed to {} bytes, the chunk says {size}",
                    out.len()
                ));
            }
            Ok(out)
        }
        other => Err(format!(
            "unknown chunk compression `{other}` (known: lz4, zstd, none)"
        )),
    }
}

/// A decompressed chunk being handed out record by record.
struct OpenChunk {
    records: Vec<u8>,
    pos: usize,
    /// File offset of the chunk record, for error messages.
    offset: u64,
}

/// Streams the records of an MCAP file.
pub struct McapReader {
    path: PathBuf,
    file: BufReader<File>,
    size: u64,
    pos: u64,
    chunk: Option<OpenChunk>,
    done: bool,
    /// Chunk offset → its channels, from the summary's chunk indexes.
    chunk_channels: HashMap<u64, Vec<u16>>,
    wanted: Option<HashSet<u16>>,
}

impl McapReader {
    /// Opens `path` and checks the magic.
    pub fn open(path: &Path) -> Result<McapReader> {
        let file = File::open(path).at(path)?;
        let size = file.metadata().at(path)?.len();
        let mut file = BufReader::with_capacity(1 << 20, file);
        let mut magic = [0u8; 8];
        let n = read_up_to(&mut file, &mut magic).at(path)?;
        if n < 8 || magic != MAGIC {
            return Err(Error::format(
                path,
                format!(
                    "not an MCAP file (it starts with {})",
                    magic[..n]
                        .iter()
                        .map(|b| format!("{b:02x}"))
                        .collect::<Vec<_>>()
                        .join(" ")
                ),
            ));
        }
        let mut tail = [0u8; 8];
        let ends_in_magic = size >= 16
            && file.seek(SeekFrom::Start(size - 8)).is_ok()
            && read_up_to(&mut file, &mut tail).at(path)? == 8
            && tail == MAGIC;
        if !ends_in_magic {
            return Err(Error::format(
                path,
                format!(
                    "{size} bytes that do not end in the MCAP magic: the recording was cut off (truncated) or the file is incomplete"
                ),
            ));
        }
        file.seek(SeekFrom::Start(8)).at(path)?;
        Ok(McapReader {
            path: path.to_path_buf(),
            file,
            size,
            pos: 8,
            chunk: None,
            done: false,
            chunk_channels: HashMap::new(),
            wanted: None,
        })
    }

    pub fn size(&self) -> u64 {
        self.size
    }

    /// Bytes of the file read or skipped so far.
    pub fn position(&self) -> u64 {
        self.pos
    }

    fn corrupt(&self, offset: u64, message: impl std::fmt::Display) -> Error {
        Error::format(&self.path, format!("byte {offset}: {message}"))
    }

    /// The summary section, or `None` when the file has none (written by a streaming writer,
    /// or cut off before its end). Leaves the reading position where it was.
    pub fn read_summary(&mut self) -> Result<Option<Summary>> {
        const FOOTER: u64 = 1 + 8 + 8 + 8 + 4;
        if self.size < 8 + FOOTER + 8 {
            return Ok(None);
        }
        let tail = self.read_at(self.size - FOOTER - 8, FOOTER + 8)?;
        if tail[FOOTER as usize..] != MAGIC {
            return Ok(None);
        }
        let footer_at = self.size - FOOTER - 8;
        let mut f = Fields::new(&tail);
        let opcode = f.u8("footer").map_err(|e| self.corrupt(footer_at, e))?;
        let len = f.u64("footer").map_err(|e| self.corrupt(footer_at, e))?;
        if opcode != op::FOOTER || len != 20 {
            return Err(self.corrupt(footer_at, "the file ends in its magic but not a footer"));
        }
        let start = f.u64("footer").map_err(|e| self.corrupt(footer_at, e))?;
        if start == 0 {
            return Ok(None);
        }
        if start < 8 || start > footer_at {
            return Err(self.corrupt(
                footer_at,
                format!("footer points at a summary at byte {start}, outside the file"),
            ));
        }
        let section = self.read_at(start, footer_at - start)?;
        let mut summary = Summary::default();
        let mut f = Fields::new(&section);
        while !f.done() {
            let at = start + f.pos as u64;
            let parsed = (|| {
                let opcode = f.u8("summary record opcode")?;
                let len = f.u64("summary record length")?;
                let body = f.take(len, "summary record")?;
                match opcode {
                    op::SCHEMA => {
                        let s = parse_schema(body)?;
                        summary.schemas.insert(s.id, s);
                    }
                    op::CHANNEL => {
                        let c = parse_channel(body)?;
                        summary.channels.insert(c.id, c);
                    }
                    op::CHUNK_INDEX => summary.chunk_indexes.push(parse_chunk_index(body)?),
                    op::STATISTICS => summary.message_counts = Some(parse_statistics(body)?),
                    _ => {}
                }
                Ok::<(), String>(())
            })();
            parsed.map_err(|e| self.corrupt(at, e))?;
        }
        self.chunk_channels = summary
            .chunk_indexes
            .iter()
            .map(|c| {
                let channels = c.message_index_offsets.iter().map(|&(ch, _)| ch).collect();
                (c.chunk_start_offset, channels)
            })
            .collect();
        Ok(Some(summary))
    }

    /// Skips, from now on, the chunks the summary says hold none of `channels`.
    pub fn only_channels(&mut self, channels: HashSet<u16>) {
        self.wanted = Some(channels);
    }

    fn read_at(&mut self, offset: u64, len: u64) -> Result<Vec<u8>> {
        let back = self.pos;
        self.file.seek(SeekFrom::Start(offset)).at(&self.path)?;
        let mut buf = vec![0u8; len as usize];
        self.file.read_exact(&mut buf).at(&self.path)?;
        self.file.seek(SeekFrom::Start(back)).at(&self.path)?;
        Ok(buf)
    }

    fn skip(&mut self, len: u64) -> Result<()> {
        self.file.seek_relative(len as i64).at(&self.path)?;
        self.pos += len;
        Ok(())
    }

    fn read_body(&mut self, len: u64) -> Result<Vec<u8>> {
        let mut body = vec![0u8; len as usize];
        self.file.read_exact(&mut body).at(&self.path)?;
        self.pos += len;
        Ok(body)
    }

    fn wants_chunk(&self, offset: u64) -> bool {
        match (&self.wanted, self.chunk_channels.get(&offset)) {
            (Some(wanted), Some(channels)) if !channels.is_empty() => {
                channels.iter().any(|c| wanted.contains(c))
            }
            _ => true,
        }
    }

    fn next_in_chunk(&mut self) -> Result<Option<Record>> {
        while let Some(chunk) = &mut self.chunk {
            if chunk.pos == chunk.records.len() {
                self.chunk = None;
                break;
            }
            let mut f = Fields::new(&chunk.records[chunk.pos..]);
            let parsed = (|| {
                let opcode = f.u8("record opcode")?;
                let len = f.u64("record length")?;
                let body = f.take(len, "record")?;
                let record = match opcode {
                    op::SCHEMA => Some(Record::Schema(parse_schema(body)?)),
                    op::CHANNEL => Some(Record::Channel(parse_channel(body)?)),
                    op::MESSAGE => Some(Record::Message(parse_message(body)?)),
                    _ => None,
                };
                Ok::<_, String>((record, f.pos))
            })();
            match parsed {
                Ok((record, used)) => {
                    chunk.pos += used;
                    if record.is_some() {
                        return Ok(record);
                    }
                }
                Err(e) => {
                    let (offset, at) = (chunk.offset, chunk.pos);
                    self.chunk = None;
                    self.done = true;
                    return Err(self.corrupt(offset, format!("chunk record at {at}: {e}")));
                }
            }
        }
        Ok(None)
    }

    fn open_chunk(&mut self, offset: u64, body: &[u8]) -> std::result::Result<OpenChunk, String> {
        let mut f = Fields::new(body);
        f.u64("chunk start time")?;
        f.u64("chunk end time")?;
        let size = f.u64("chunk uncompressed size")?;
        let crc = f.u32("chunk uncompressed crc")?;
        let compression = f.string("chunk compression")?;
        let len = f.u64("chunk records length")?;
        let data = f.take(len, "chunk records")?;
        if size > MAX_CHUNK {
            return Err(format!(
                "a chunk of {size} bytes uncompressed exceeds the {} MiB limit",
                MAX_CHUNK >> 20
            ));
        }
        let records = decompress(&compression, data, size)?;
        if crc != 0 && super::crc32(&records) != crc {
            return Err("chunk CRC mismatch: the chunk is corrupt".into());
        }
        Ok(OpenChunk {
            records,
            pos: 0,
            offset,
        })
    }

    /// The next schema, channel or message in file order; `None` after the data section.
    pub fn next_record(&mut self) -> Result<Option<Record>> {
        loop {
            if let Some(record) = self.next_in_chunk()? {
                return Ok(Some(record));
            }
            if self.done {
                return Ok(None);
            }
            let at = self.pos;
            let mut head = [0u8; 9];
            let n = read_up_to(&mut self.file, &mut head).at(&self.path)?;
            self.pos += n as u64;
            if n < 9 {
                self.done = true;
                return Err(
                    self.corrupt(at, "the file ends before its data end record (truncated)")
                );
            }
            let opcode = head[0];
            let len = u64::from_le_bytes(head[1..].try_into().unwrap());
            let left = self.size - self.pos;
            if len > left {
                self.done = true;
                return Err(self.corrupt(
                    at,
                    format!(
                        "record {opcode:#04x} claims {len} bytes, {left} are left (truncated or corrupt)"
                    ),
                ));
            }
            let record = match opcode {
                op::DATA_END | op::FOOTER => {
                    self.done = true;
                    return Ok(None);
                }
                op::CHUNK if !self.wants_chunk(at) => {
                    self.skip(len)?;
                    continue;
                }
                op::CHUNK => {
                    let body = self.read_body(len)?;
                    match self.open_chunk(at, &body) {
                        Ok(chunk) => self.chunk = Some(chunk),
                        Err(e) => {
                            self.done = true;
                            return Err(self.corrupt(at, e));
                        }
                    }
                    continue;
                }
                op::SCHEMA | op::CHANNEL | op::MESSAGE => {
                    let body = self.read_body(len)?;
                    match opcode {
                        op::SCHEMA => parse_schema(&body).map(Record::Schema),
                        op::CHANNEL => parse_channel(&body).map(Record::Channel),
                        _ => parse_message(&body).map(Record::Message),
                    }
                }
                _ => {
                    self.skip(len)?;
                    continue;
                }
            };
            return record.map(Some).map_err(|e| {
                self.done = true;
                self.corrupt(at, e)
            });
        }
    }
}

/// Reads until `buf` is full or the source ends; returns the bytes read.
fn read_up_to(source: &mut impl Read, buf: &mut [u8]) -> std::io::Result<usize> {
    let mut n = 0;
    while n < buf.len() {
        match source.read(&mut buf[n..]) {
            Ok(0) => break,
            Ok(k) => n += k,
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
            Err(e) => return Err(e),
        }
    }
    Ok(n)
}
