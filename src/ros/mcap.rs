//! MCAP, the container of ROS 2 bags since Iron, read and written through Foxglove's `mcap`
//! crate (the library of Foxglove's tools and of the ROS 2 MCAP storage plugin).
//!
//! [`McapReader`] hands out a bag's schemas, channels and messages one chunk in memory at a
//! time. A bag with a summary is read through its chunk indexes: only the chunks that hold a
//! wanted channel are read and decompressed. A bag without one (a streaming recorder's, or one
//! cut off before its end) is streamed front to back. [`McapWriter`] writes chunked, compressed
//! bags with a full summary, or streaming ones without it. Errors name the file and carry what
//! the crate reports (truncated, bad CRC, unknown compression, wrong magic).

use crate::error::{Error, IoContext, Result};
use mcap::records::{op, ChunkIndex, Record as McapRecord};
use mcap::sans_io::linear_reader::{LinearReadEvent, LinearReader, LinearReaderOptions};
use std::collections::{BTreeMap, HashSet, VecDeque};
use std::fs::File;
use std::io::{BufReader, Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

/// Chunks and records larger than this are refused (writers use 1–8 MiB chunks), so a corrupt
/// length cannot make a reader allocate without bound.
const MAX_RECORD: usize = 1 << 30;

/// A message schema (`ros2msg` text for ROS 2).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Schema {
    pub id: u16,
    pub name: String,
    pub encoding: String,
    pub data: Vec<u8>,
}

/// A topic and the schema of its messages.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Channel {
    pub id: u16,
    pub schema_id: u16,
    pub topic: String,
    pub message_encoding: String,
}

/// One message: its channel, times (ns) and encoded payload.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Message {
    pub channel: u16,
    pub sequence: u32,
    pub log_time: u64,
    pub publish_time: u64,
    pub data: Vec<u8>,
}

/// A record a reader hands out.
#[derive(Clone, Debug, PartialEq)]
pub enum Record {
    Schema(Schema),
    Channel(Channel),
    Message(Message),
}

impl Record {
    /// The records ccl uses; `None` for every other kind.
    fn from_mcap(record: McapRecord<'_>) -> Option<Record> {
        Some(match record {
            McapRecord::Schema { header, data } => Record::Schema(Schema {
                id: header.id,
                name: header.name,
                encoding: header.encoding,
                data: data.into_owned(),
            }),
            McapRecord::Channel(c) => Record::Channel(Channel {
                id: c.id,
                schema_id: c.schema_id,
                topic: c.topic,
                message_encoding: c.message_encoding,
            }),
            McapRecord::Message { header, data } => Record::Message(Message {
                channel: header.channel_id,
                sequence: header.sequence,
                log_time: header.log_time,
                publish_time: header.publish_time,
                data: data.into_owned(),
            }),
            _ => return None,
        })
    }
}

/// The summary section: everything needed to pick topics without reading the data.
#[derive(Clone, Debug, Default)]
pub struct Summary {
    pub schemas: BTreeMap<u16, Schema>,
    pub channels: BTreeMap<u16, Channel>,
    /// Messages per channel, from the statistics record when there is one.
    pub message_counts: Option<BTreeMap<u16, u64>>,
    /// Where each chunk lies and which channels it holds.
    pub chunk_indexes: Vec<ChunkIndex>,
}

/// The records a reader parses; every other record is skipped unparsed (the crate's parser
/// is not hardened against every corrupt record kind, and ccl needs none of the others).
const DATA_RECORDS: [u8; 3] = [op::SCHEMA, op::CHANNEL, op::MESSAGE];
const SUMMARY_RECORDS: [u8; 4] = [op::SCHEMA, op::CHANNEL, op::CHUNK_INDEX, op::STATISTICS];

/// The footer record (opcode, length, summary start, summary offset start, CRC) and the magic.
const FOOTER_AND_MAGIC: u64 = 1 + 8 + 8 + 8 + 4 + 8;

/// One pass of the crate's reader over a stretch of the file: the whole file, one chunk
/// record that a chunk index names, or the summary section.
struct Pass {
    reader: Box<LinearReader>,
    /// Bytes of the file the pass may still read.
    left: u64,
}

impl Pass {
    fn new(whole_file: bool, left: u64) -> Pass {
        // Every chunk's CRC is checked before its records are handed out, and no record or
        // chunk may claim more than MAX_RECORD bytes.
        let options = LinearReaderOptions::default()
            .with_skip_start_magic(!whole_file)
            .with_skip_end_magic(!whole_file)
            .with_prevalidate_chunk_crcs(true)
            .with_record_length_limit(MAX_RECORD);
        Pass {
            reader: Box::new(LinearReader::new_with_options(options)),
            left,
        }
    }
}

/// Where the reader takes its records from.
enum Source {
    /// Nothing read yet: the summary decides between the two paths on the first record.
    Unstarted,
    /// Front to back, for a bag without chunk indexes.
    Stream(Pass),
    /// The chunks the summary's chunk indexes name, in file order, one pass each.
    Indexed {
        chunks: VecDeque<ChunkIndex>,
        chunk: Option<Pass>,
    },
    Done,
}

/// Reads the schemas, channels and messages of an MCAP file.
pub struct McapReader {
    path: PathBuf,
    file: BufReader<File>,
    size: u64,
    /// Bytes of the file read or skipped so far.
    pos: u64,
    summary: Option<Option<Summary>>,
    wanted: Option<HashSet<u16>>,
    source: Source,
}

impl McapReader {
    /// Opens `path` and checks that it starts and ends with the MCAP magic.
    pub fn open(path: &Path) -> Result<McapReader> {
        let file = File::open(path).at(path)?;
        let size = file.metadata().at(path)?.len();
        let mut file = BufReader::with_capacity(1 << 20, file);
        let mut head = Vec::with_capacity(8);
        (&mut file).take(8).read_to_end(&mut head).at(path)?;
        if head != mcap::MAGIC {
            let bytes: Vec<String> = head.iter().map(|b| format!("{b:02x}")).collect();
            return Err(Error::format(
                path,
                format!(
                    "not an MCAP file (wrong magic: it starts with {})",
                    bytes.join(" ")
                ),
            ));
        }
        let mut tail = Vec::with_capacity(8);
        if size >= 16 {
            file.seek(SeekFrom::Start(size - 8)).at(path)?;
            (&mut file).take(8).read_to_end(&mut tail).at(path)?;
        }
        if tail != mcap::MAGIC {
            return Err(Error::format(
                path,
                format!(
                    "{size} bytes that do not end in the MCAP magic: the recording was cut off (truncated) or the file is incomplete"
                ),
            ));
        }
        file.seek(SeekFrom::Start(0)).at(path)?;
        Ok(McapReader {
            path: path.to_path_buf(),
            file,
            size,
            pos: 0,
            summary: None,
            wanted: None,
            source: Source::Unstarted,
        })
    }

    pub fn size(&self) -> u64 {
        self.size
    }

    /// Bytes of the file read or skipped so far.
    pub fn position(&self) -> u64 {
        self.pos
    }

    fn corrupt(&self, what: impl std::fmt::Display) -> Error {
        Error::format(&self.path, what.to_string())
    }

    /// The summary section, or `None` when the file has none (written by a streaming writer,
    /// or cut off before its end).
    pub fn read_summary(&mut self) -> Result<Option<Summary>> {
        Ok(self.summary()?.cloned())
    }

    /// The summary section, read on first use.
    fn summary(&mut self) -> Result<Option<&Summary>> {
        if self.summary.is_none() {
            self.summary = Some(self.summary_section()?);
        }
        Ok(self.summary.as_ref().and_then(Option::as_ref))
    }

    fn summary_section(&mut self) -> Result<Option<Summary>> {
        if self.size < 8 + FOOTER_AND_MAGIC {
            return Ok(None);
        }
        let footer_at = self.size - FOOTER_AND_MAGIC;
        self.file.seek(SeekFrom::Start(footer_at)).at(&self.path)?;
        let mut footer = [0u8; 29];
        self.file.read_exact(&mut footer).at(&self.path)?;
        if footer[0] != op::FOOTER {
            return Err(self.corrupt(format!(
                "byte {footer_at}: the file ends in the MCAP magic but not in a footer"
            )));
        }
        let start = match mcap::parse_record(op::FOOTER, &footer[9..]) {
            Ok(McapRecord::Footer(f)) => f.summary_start,
            Ok(_) => unreachable!("parsed as a footer"),
            Err(e) => return Err(self.corrupt(format!("footer: {e}"))),
        };
        if start == 0 {
            return Ok(None);
        }
        if start < 8 || start > footer_at {
            return Err(self.corrupt(format!(
                "the footer points at a summary at byte {start}, outside the file"
            )));
        }
        self.file.seek(SeekFrom::Start(start)).at(&self.path)?;
        let mut pass = Pass::new(false, footer_at - start);
        let mut summary = Summary::default();
        while let Some(record) = self.next_in_pass(&mut pass, &SUMMARY_RECORDS)? {
            match record {
                McapRecord::Statistics(s) => {
                    summary.message_counts = Some(s.channel_message_counts)
                }
                McapRecord::ChunkIndex(c) => summary.chunk_indexes.push(c),
                other => match Record::from_mcap(other) {
                    Some(Record::Schema(s)) => {
                        summary.schemas.insert(s.id, s);
                    }
                    Some(Record::Channel(c)) => {
                        summary.channels.insert(c.id, c);
                    }
                    _ => {}
                },
            }
        }
        self.file.seek(SeekFrom::Start(0)).at(&self.path)?;
        Ok(Some(summary))
    }

    /// Skips, from now on, the chunks the summary says hold none of `channels`.
    pub fn only_channels(&mut self, channels: HashSet<u16>) {
        self.wanted = Some(channels);
    }

    fn start(&mut self) -> Result<Source> {
        let mut chunks = self
            .summary()?
            .map(|s| s.chunk_indexes.clone())
            .unwrap_or_default();
        if chunks.is_empty() {
            self.file.seek(SeekFrom::Start(0)).at(&self.path)?;
            return Ok(Source::Stream(Pass::new(true, u64::MAX)));
        }
        chunks.sort_by_key(|c| c.chunk_start_offset);
        Ok(Source::Indexed {
            chunks: chunks.into(),
            chunk: None,
        })
    }

    fn wants(&self, chunk: &ChunkIndex) -> bool {
        match &self.wanted {
            Some(wanted) if !chunk.message_index_offsets.is_empty() => chunk
                .message_index_offsets
                .keys()
                .any(|c| wanted.contains(c)),
            _ => true,
        }
    }

    /// A pass over the chunk record `index` names.
    fn chunk_pass(&mut self, index: &ChunkIndex) -> Result<Pass> {
        let at = index.chunk_start_offset;
        let inside = at
            .checked_add(index.chunk_length)
            .is_some_and(|end| at >= 8 && end <= self.size);
        if !inside {
            return Err(self.corrupt(format!(
                "a chunk index names {} bytes at byte {at}, outside the file of {} bytes",
                index.chunk_length, self.size
            )));
        }
        self.file.seek(SeekFrom::Start(at)).at(&self.path)?;
        Ok(Pass::new(false, index.chunk_length))
    }

    /// The next record of `pass` whose opcode is in `wanted` (records inside chunks
    /// included); `None` at the pass's end, or at the data end record.
    fn next_in_pass(
        &mut self,
        pass: &mut Pass,
        wanted: &[u8],
    ) -> Result<Option<McapRecord<'static>>> {
        while let Some(event) = pass.reader.next_event() {
            let event = event.map_err(|e| format!("near byte {}: {e}", self.pos));
            match event.map_err(|e| self.corrupt(e))? {
                LinearReadEvent::ReadRequest(n) => {
                    let n = n.min(pass.left.min(usize::MAX as u64) as usize);
                    let read = self.file.read(pass.reader.insert(n)).at(&self.path)?;
                    pass.reader.notify_read(read);
                    pass.left -= read as u64;
                    self.pos += read as u64;
                }
                LinearReadEvent::Record { opcode, .. } if opcode == op::DATA_END => break,
                LinearReadEvent::Record { opcode, data } if wanted.contains(&opcode) => {
                    let record = mcap::parse_record(opcode, data)
                        .map(McapRecord::into_owned)
                        .map_err(|e| format!("record {opcode:#04x} near byte {}: {e}", self.pos));
                    return record.map(Some).map_err(|e| self.corrupt(e));
                }
                LinearReadEvent::Record { .. } => {}
            }
        }
        Ok(None)
    }

    fn next_data_record(&mut self, pass: &mut Pass) -> Result<Option<Record>> {
        while let Some(record) = self.next_in_pass(pass, &DATA_RECORDS)? {
            if let Some(record) = Record::from_mcap(record) {
                return Ok(Some(record));
            }
        }
        Ok(None)
    }

    /// The next schema, channel or message in file order; `None` after the data section. After
    /// an error the reader hands out nothing more.
    pub fn next_record(&mut self) -> Result<Option<Record>> {
        loop {
            match std::mem::replace(&mut self.source, Source::Done) {
                Source::Unstarted => self.source = self.start()?,
                Source::Stream(mut pass) => {
                    let record = self.next_data_record(&mut pass)?;
                    if record.is_some() {
                        self.source = Source::Stream(pass);
                    }
                    return Ok(record);
                }
                Source::Indexed {
                    chunks,
                    chunk: Some(mut pass),
                } => {
                    let record = self.next_data_record(&mut pass)?;
                    let chunk = record.is_some().then_some(pass);
                    self.source = Source::Indexed { chunks, chunk };
                    if record.is_some() {
                        return Ok(record);
                    }
                }
                Source::Indexed {
                    mut chunks,
                    chunk: None,
                } => {
                    let Some(index) = chunks.pop_front() else {
                        return Ok(None);
                    };
                    self.pos = index.chunk_start_offset;
                    let chunk = if self.wants(&index) {
                        Some(self.chunk_pass(&index)?)
                    } else {
                        self.pos += index.chunk_length;
                        None
                    };
                    self.source = Source::Indexed { chunks, chunk };
                }
                Source::Done => return Ok(None),
            }
        }
    }
}

/// How chunks are compressed.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Compression {
    None,
    Lz4,
    Zstd,
}

/// ccl's bags: the `ros2` profile, 4 MiB chunks compressed with `compression`, a full
/// summary (schemas, channels, statistics, chunk indexes) and message indexes.
pub fn write_options(compression: Compression) -> mcap::WriteOptions {
    mcap::WriteOptions::new()
        .profile("ros2")
        .library("ccl")
        .chunk_size(Some(4 << 20))
        .compression(match compression {
            Compression::None => None,
            Compression::Lz4 => Some(mcap::Compression::Lz4),
            Compression::Zstd => Some(mcap::Compression::Zstd),
        })
        // One thread per chunk: the same bytes on every machine.
        .compression_threads(0)
}

/// `options` without a summary section, as a streaming recorder (or one that could not seek)
/// writes: readers must then stream the whole file.
pub fn without_summary(options: mcap::WriteOptions) -> mcap::WriteOptions {
    options
        .emit_summary_records(false)
        .emit_summary_offsets(false)
}

/// Writes an MCAP file; call [`McapWriter::finish`] to write the summary and footer.
pub struct McapWriter<W: Write + Seek> {
    inner: mcap::Writer<W>,
    path: PathBuf,
}

impl<W: Write + Seek> McapWriter<W> {
    /// Starts a bag with [`write_options`]; `path` only names the file in errors.
    pub fn new(
        out: W,
        path: impl Into<PathBuf>,
        compression: Compression,
    ) -> Result<McapWriter<W>> {
        Self::with_options(out, path, write_options(compression))
    }

    pub fn with_options(
        out: W,
        path: impl Into<PathBuf>,
        options: mcap::WriteOptions,
    ) -> Result<McapWriter<W>> {
        let path = path.into();
        let inner = options
            .create(out)
            .map_err(|e| Error::format(&path, e.to_string()))?;
        Ok(McapWriter { inner, path })
    }

    fn fail(&self, e: mcap::McapError) -> Error {
        Error::format(&self.path, e.to_string())
    }

    /// Adds a schema; returns its id.
    pub fn add_schema(&mut self, name: &str, encoding: &str, data: &[u8]) -> Result<u16> {
        self.inner
            .add_schema(name, encoding, data)
            .map_err(|e| self.fail(e))
    }

    /// Adds a channel on `topic` for messages of `schema`; returns its id.
    pub fn add_channel(&mut self, schema: u16, topic: &str, encoding: &str) -> Result<u16> {
        self.inner
            .add_channel(schema, topic, encoding, &BTreeMap::new())
            .map_err(|e| self.fail(e))
    }

    /// Appends a message (log time = publish time = `time` ns).
    pub fn write(&mut self, channel: u16, sequence: u32, time: u64, data: &[u8]) -> Result<()> {
        let header = mcap::records::MessageHeader {
            channel_id: channel,
            sequence,
            log_time: time,
            publish_time: time,
        };
        self.inner
            .write_to_known_channel(&header, data)
            .map_err(|e| self.fail(e))
    }

    /// Writes the last chunk, the data end, the summary and the footer.
    pub fn finish(mut self) -> Result<W> {
        self.inner.finish().map_err(|e| self.fail(e))?;
        let mut out = self.inner.into_inner();
        out.flush().at(&self.path)?;
        Ok(out)
    }
}
