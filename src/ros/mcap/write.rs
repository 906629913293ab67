//! Writes chunked, indexed MCAP files: schemas and channels first, messages in compressed
//! chunks (each followed by its message indexes), and a summary section with the schemas,
//! channels, statistics and chunk indexes, so readers can pick topics without a full pass.

use super::{crc32, op, ChunkIndex, MAGIC};
use crate::error::{IoContext, Result};
use std::collections::BTreeMap;
use std::io::{Seek, Write};
use std::path::PathBuf;

/// How chunks are compressed.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Compression {
    None,
    Lz4,
    Zstd,
}

impl Compression {
    fn name(self) -> &'static str {
        match self {
            Compression::None => "",
            Compression::Lz4 => "lz4",
            Compression::Zstd => "zstd",
        }
    }

    fn compress(self, data: &[u8]) -> std::io::Result<Vec<u8>> {
        match self {
            Compression::None => Ok(data.to_vec()),
            Compression::Lz4 => {
                let mut enc = lz4_flex::frame::FrameEncoder::new(Vec::new());
                enc.write_all(data)?;
                enc.finish().map_err(std::io::Error::other)
            }
            Compression::Zstd => Ok(ruzstd::encoding::compress_to_vec(
                data,
                ruzstd::encoding::CompressionLevel::Fastest,
            )),
        }
    }
}

fn string(out: &mut Vec<u8>, s: &str) {
    out.extend_from_slice(&(s.len() as u32).to_le_bytes());
    out.extend_from_slice(s.as_bytes());
}

fn record(out: &mut Vec<u8>, opcode: u8, body: &[u8]) {
    out.push(opcode);
    out.extend_from_slice(&(body.len() as u64).to_le_bytes());
    out.extend_from_slice(body);
}

fn u16_u64_map(entries: impl Iterator<Item = (u16, u64)>) -> Vec<u8> {
    let mut body = vec![];
    for (k, v) in entries {
        body.extend_from_slice(&k.to_le_bytes());
        body.extend_from_slice(&v.to_le_bytes());
    }
    let mut out = (body.len() as u32).to_le_bytes().to_vec();
    out.extend(body);
    out
}

/// Writes an MCAP file; call [`McapWriter::finish`] to write the summary and footer.
pub struct McapWriter<W: Write + Seek> {
    out: W,
    path: PathBuf,
    offset: u64,
    compression: Compression,
    chunk_size: usize,
    /// Schema and channel records, repeated in the summary.
    definitions: Vec<u8>,
    chunk: Vec<u8>,
    chunk_times: Option<(u64, u64)>,
    /// Per channel, (log time, offset in the chunk) of the chunk's messages.
    chunk_messages: BTreeMap<u16, Vec<(u64, u64)>>,
    chunk_indexes: Vec<ChunkIndex>,
    counts: BTreeMap<u16, u64>,
    times: Option<(u64, u64)>,
    schemas: u16,
    channels: u32,
    summary: bool,
}

impl<W: Write + Seek> McapWriter<W> {
    /// Starts a file with the `ros2` profile; `path` only names the file in errors.
    pub fn new(
        mut out: W,
        path: impl Into<PathBuf>,
        compression: Compression,
    ) -> Result<McapWriter<W>> {
        let path = path.into();
        let mut head = MAGIC.to_vec();
        let mut body = vec![];
        string(&mut body, "ros2");
        string(&mut body, "ccl");
        record(&mut head, op::HEADER, &body);
        out.write_all(&head).at(&path)?;
        Ok(McapWriter {
            out,
            path,
            offset: head.len() as u64,
            compression,
            chunk_size: 4 << 20,
            definitions: vec![],
            chunk: vec![],
            chunk_times: None,
            chunk_messages: BTreeMap::new(),
            chunk_indexes: vec![],
            counts: BTreeMap::new(),
            times: None,
            schemas: 0,
            channels: 0,
            summary: true,
        })
    }

    /// Target uncompressed size of a chunk (default 4 MiB).
    pub fn with_chunk_size(mut self, bytes: usize) -> Self {
        self.chunk_size = bytes;
        self
    }

    /// Ends the file without a summary section, as a streaming writer (or a recorder that
    /// could not seek) does; readers must then stream the whole file.
    pub fn without_summary(mut self) -> Self {
        self.summary = false;
        self
    }

    fn emit(&mut self, bytes: &[u8]) -> Result<()> {
        self.out.write_all(bytes).at(&self.path)?;
        self.offset += bytes.len() as u64;
        Ok(())
    }

    /// Adds a schema; returns its id.
    pub fn add_schema(&mut self, name: &str, encoding: &str, data: &[u8]) -> Result<u16> {
        self.schemas += 1;
        let id = self.schemas;
        let mut body = id.to_le_bytes().to_vec();
        string(&mut body, name);
        string(&mut body, encoding);
        body.extend_from_slice(&(data.len() as u32).to_le_bytes());
        body.extend_from_slice(data);
        let mut rec = vec![];
        record(&mut rec, op::SCHEMA, &body);
        self.emit(&rec)?;
        self.definitions.extend(rec);
        Ok(id)
    }

    /// Adds a channel on `topic` for messages of `schema`; returns its id.
    pub fn add_channel(&mut self, schema: u16, topic: &str, encoding: &str) -> Result<u16> {
        let id = self.channels as u16;
        self.channels += 1;
        let mut body = id.to_le_bytes().to_vec();
        body.extend_from_slice(&schema.to_le_bytes());
        string(&mut body, topic);
        string(&mut body, encoding);
        body.extend_from_slice(&0u32.to_le_bytes()); // no metadata
        let mut rec = vec![];
        record(&mut rec, op::CHANNEL, &body);
        self.emit(&rec)?;
        self.definitions.extend(rec);
        self.counts.insert(id, 0);
        Ok(id)
    }

    /// Appends a message (log time = publish time = `time` ns).
    pub fn write(&mut self, channel: u16, sequence: u32, time: u64, data: &[u8]) -> Result<()> {
        let mut body = Vec::with_capacity(22 + data.len());
        body.extend_from_slice(&channel.to_le_bytes());
        body.extend_from_slice(&sequence.to_le_bytes());
        body.extend_from_slice(&time.to_le_bytes());
        body.extend_from_slice(&time.to_le_bytes());
        body.extend_from_slice(data);
        self.chunk_messages
            .entry(channel)
            .or_default()
            .push((time, self.chunk.len() as u64));
        record(&mut self.chunk, op::MESSAGE, &body);
        let span = |t: Option<(u64, u64)>| {
            Some(t.map_or((time, time), |(a, b)| (a.min(time), b.max(time))))
        };
        self.chunk_times = span(self.chunk_times);
        self.times = span(self.times);
        *self.counts.entry(channel).or_default() += 1;
        if self.chunk.len() >= self.chunk_size {
            self.flush_chunk()?;
        }
        Ok(())
    }

    fn flush_chunk(&mut self) -> Result<()> {
        let Some((start, end)) = self.chunk_times.take() else {
            return Ok(());
        };
        let records = std::mem::take(&mut self.chunk);
        let compressed = self.compression.compress(&records).at(&self.path)?;
        let mut body = vec![];
        body.extend_from_slice(&start.to_le_bytes());
        body.extend_from_slice(&end.to_le_bytes());
        body.extend_from_slice(&(records.len() as u64).to_le_bytes());
        body.extend_from_slice(&crc32(&records).to_le_bytes());
        string(&mut body, self.compression.name());
        body.extend_from_slice(&(compressed.len() as u64).to_le_bytes());
        body.extend_from_slice(&compressed);
        let mut rec = vec![];
        record(&mut rec, op::CHUNK, &body);
        let chunk_start = self.offset;
        self.emit(&rec)?;
        let index_start = self.offset;
        let mut offsets = vec![];
        for (channel, entries) in std::mem::take(&mut self.chunk_messages) {
            let mut body = channel.to_le_bytes().to_vec();
            body.extend_from_slice(&((entries.len() * 16) as u32).to_le_bytes());
            for (t, o) in entries {
                body.extend_from_slice(&t.to_le_bytes());
                body.extend_from_slice(&o.to_le_bytes());
            }
            let mut rec = vec![];
            record(&mut rec, op::MESSAGE_INDEX, &body);
            offsets.push((channel, self.offset));
            self.emit(&rec)?;
        }
        self.chunk_indexes.push(ChunkIndex {
            message_start_time: start,
            message_end_time: end,
            chunk_start_offset: chunk_start,
            chunk_length: rec.len() as u64,
            message_index_offsets: offsets,
            message_index_length: self.offset - index_start,
            compression: self.compression.name().to_string(),
            compressed_size: compressed.len() as u64,
            uncompressed_size: records.len() as u64,
        });
        Ok(())
    }

    /// Writes the last chunk, the data end, the summary and the footer.
    pub fn finish(mut self) -> Result<W> {
        self.flush_chunk()?;
        let mut tail = vec![];
        record(&mut tail, op::DATA_END, &0u32.to_le_bytes());
        if !self.summary {
            record(&mut tail, op::FOOTER, &[0u8; 20]);
            tail.extend_from_slice(&MAGIC);
            self.emit(&tail)?;
            self.out.flush().at(&self.path)?;
            return Ok(self.out);
        }
        let summary_start = self.offset + tail.len() as u64;
        tail.extend_from_slice(&self.definitions);
        let (start, end) = self.times.unwrap_or((0, 0));
        let mut stats = vec![];
        stats.extend_from_slice(&self.counts.values().sum::<u64>().to_le_bytes());
        stats.extend_from_slice(&self.schemas.to_le_bytes());
        stats.extend_from_slice(&self.channels.to_le_bytes());
        stats.extend_from_slice(&0u32.to_le_bytes()); // attachments
        stats.extend_from_slice(&0u32.to_le_bytes()); // metadata
        stats.extend_from_slice(&(self.chunk_indexes.len() as u32).to_le_bytes());
        stats.extend_from_slice(&start.to_le_bytes());
        stats.extend_from_slice(&end.to_le_bytes());
        stats.extend(u16_u64_map(self.counts.iter().map(|(&k, &v)| (k, v))));
        record(&mut tail, op::STATISTICS, &stats);
        for c in &self.chunk_indexes {
            let mut body = vec![];
            for v in [
                c.message_start_time,
                c.message_end_time,
                c.chunk_start_offset,
                c.chunk_length,
            ] {
                body.extend_from_slice(&v.to_le_bytes());
            }
            body.extend(u16_u64_map(c.message_index_offsets.iter().copied()));
            body.extend_from_slice(&c.message_index_length.to_le_bytes());
            string(&mut body, &c.compression);
            body.extend_from_slice(&c.compressed_size.to_le_bytes());
            body.extend_from_slice(&c.uncompressed_size.to_le_bytes());
            record(&mut tail, op::CHUNK_INDEX, &body);
        }
        let mut footer = summary_start.to_le_bytes().to_vec();
        footer.extend_from_slice(&0u64.to_le_bytes()); // no summary offsets
        footer.extend_from_slice(&0u32.to_le_bytes()); // no summary CRC
        record(&mut tail, op::FOOTER, &footer);
        tail.extend_from_slice(&MAGIC);
        self.emit(&tail)?;
        self.out.flush().at(&self.path)?;
        Ok(self.out)
    }
}
