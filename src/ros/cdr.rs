//! OMG CDR, the wire format of ROS 2 messages (`message_encoding = "cdr"` in MCAP).
//!
//! A message starts with a 4-byte encapsulation header, `00 01` for little-endian and `00 00`
//! for big-endian data, then two option bytes. Every primitive is aligned to its own size,
//! counted from the end of that header; strings are a u32 length that includes the NUL, then
//! the bytes; sequences are a u32 count, then the elements; fixed arrays have no count.

/// Why a CDR buffer could not be decoded: what was being read, and at which byte.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("CDR byte {offset}: {message}")]
pub struct CdrError {
    pub offset: usize,
    pub message: String,
}

/// Reads a CDR buffer front to back.
pub struct CdrReader<'a> {
    body: &'a [u8],
    pos: usize,
    little: bool,
}

impl<'a> CdrReader<'a> {
    /// Checks the encapsulation header and positions the reader after it.
    pub fn new(bytes: &'a [u8]) -> Result<Self, CdrError> {
        let little = match bytes {
            [0, 1, _, _, ..] => true,
            [0, 0, _, _, ..] => false,
            [a, b, _, _, ..] => {
                return Err(CdrError {
                    offset: 0,
                    message: format!(
                        "encapsulation {a:02x} {b:02x} is not plain CDR (00 00 big-endian or 00 01 little-endian)"
                    ),
                })
            }
            _ => {
                return Err(CdrError {
                    offset: 0,
                    message: format!(
                        "{} bytes, shorter than the 4-byte encapsulation header",
                        bytes.len()
                    ),
                })
            }
        };
        Ok(CdrReader {
            body: &bytes[4..],
            pos: 0,
            little,
        })
    }

    pub fn is_little_endian(&self) -> bool {
        self.little
    }

    fn error(&self, message: impl Into<String>) -> CdrError {
        CdrError {
            offset: self.pos + 4,
            message: message.into(),
        }
    }

    fn align(&mut self, size: usize) {
        self.pos = self.pos.div_ceil(size) * size;
    }

    /// The next `n` bytes, unaligned.
    pub fn take(&mut self, n: usize, what: &str) -> Result<&'a [u8], CdrError> {
        let end = self.pos.checked_add(n).filter(|&e| e <= self.body.len());
        match end {
            Some(end) => {
                let out = &self.body[self.pos..end];
                self.pos = end;
                Ok(out)
            }
            None => Err(self.error(format!(
                "{what}: needs {n} bytes, {} left",
                self.body.len().saturating_sub(self.pos)
            ))),
        }
    }

    fn fixed<const N: usize>(&mut self, what: &str) -> Result<[u8; N], CdrError> {
        self.align(N);
        let b: [u8; N] = self
            .take(N, what)?
            .try_into()
            .expect("take returned N bytes");
        Ok(b)
    }

    pub fn u8(&mut self, what: &str) -> Result<u8, CdrError> {
        Ok(self.take(1, what)?[0])
    }

    pub fn bool(&mut self, what: &str) -> Result<bool, CdrError> {
        Ok(self.u8(what)? != 0)
    }

    pub fn u16(&mut self, what: &str) -> Result<u16, CdrError> {
        let b = self.fixed::<2>(what)?;
        Ok(if self.little {
            u16::from_le_bytes(b)
        } else {
            u16::from_be_bytes(b)
        })
    }

    pub fn u32(&mut self, what: &str) -> Result<u32, CdrError> {
        let b = self.fixed::<4>(what)?;
        Ok(if self.little {
            u32::from_le_bytes(b)
        } else {
            u32::from_be_bytes(b)
        })
    }

    pub fn i32(&mut self, what: &str) -> Result<i32, CdrError> {
        Ok(self.u32(what)? as i32)
    }

    pub fn f64(&mut self, what: &str) -> Result<f64, CdrError> {
        let b = self.fixed::<8>(what)?;
        Ok(if self.little {
            f64::from_le_bytes(b)
        } else {
            f64::from_be_bytes(b)
        })
    }

    /// A string: u32 length including the terminating NUL, then the bytes.
    pub fn string(&mut self, what: &str) -> Result<String, CdrError> {
        let n = self.u32(what)? as usize;
        let bytes = self.take(n, what)?;
        // Some writers send an empty string as length 0 without the NUL.
        let text = match bytes.split_last() {
            Some((0, text)) => text,
            Some(_) => return Err(self.error(format!("{what}: string without its NUL"))),
            None => &[],
        };
        String::from_utf8(text.to_vec()).map_err(|_| self.error(format!("{what}: not UTF-8")))
    }

    /// The element count of a sequence whose elements take at least `min_size` bytes each,
    /// checked against what is left so that a corrupt count cannot ask for a huge allocation.
    pub fn sequence_len(&mut self, min_size: usize, what: &str) -> Result<usize, CdrError> {
        let n = self.u32(what)? as usize;
        let left = self.body.len() - self.pos.min(self.body.len());
        if n.saturating_mul(min_size.max(1)) > left {
            return Err(self.error(format!(
                "{what}: {n} elements cannot fit in the {left} bytes left"
            )));
        }
        Ok(n)
    }

    /// A `uint8[]` sequence.
    pub fn byte_sequence(&mut self, what: &str) -> Result<&'a [u8], CdrError> {
        let n = self.sequence_len(1, what)?;
        self.take(n, what)
    }
}

/// Writes a CDR buffer with its encapsulation header.
pub struct CdrWriter {
    buf: Vec<u8>,
    little: bool,
}

impl CdrWriter {
    pub fn new(little: bool) -> CdrWriter {
        CdrWriter {
            buf: vec![0, little as u8, 0, 0],
            little,
        }
    }

    fn align(&mut self, size: usize) {
        let body = self.buf.len() - 4;
        self.buf.resize(4 + body.div_ceil(size) * size, 0);
    }

    pub fn u8(&mut self, v: u8) {
        self.buf.push(v);
    }

    pub fn bool(&mut self, v: bool) {
        self.buf.push(v as u8);
    }

    /// An aligned primitive in the writer's byte order.
    fn put<const N: usize>(&mut self, little: [u8; N], big: [u8; N]) {
        self.align(N);
        self.buf
            .extend_from_slice(if self.little { &little } else { &big });
    }

    pub fn u16(&mut self, v: u16) {
        self.put(v.to_le_bytes(), v.to_be_bytes());
    }

    pub fn u32(&mut self, v: u32) {
        self.put(v.to_le_bytes(), v.to_be_bytes());
    }

    pub fn i32(&mut self, v: i32) {
        self.u32(v as u32);
    }

    pub fn f64(&mut self, v: f64) {
        self.put(v.to_le_bytes(), v.to_be_bytes());
    }

    pub fn string(&mut self, v: &str) {
        self.u32(v.len() as u32 + 1);
        self.buf.extend_from_slice(v.as_bytes());
        self.buf.push(0);
    }

    pub fn sequence_len(&mut self, n: usize) {
        self.u32(n as u32);
    }

    pub fn byte_sequence(&mut self, v: &[u8]) {
        self.sequence_len(v.len());
        self.buf.extend_from_slice(v);
    }

    pub fn finish(self) -> Vec<u8> {
        self.buf
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn alignment_counts_from_after_the_header() {
        for little in [true, false] {
            let mut w = CdrWriter::new(little);
            w.string("abcd"); // odd length with its NUL: the u32 after it needs padding
            w.u32(9);
            w.u8(7);
            w.f64(1.5);
            w.u16(3);
            w.u32(11);
            let bytes = w.finish();
            // header 4 | len 4 | "abcd\0" 5 | pad 3 | u32 4 | u8 1 | pad 7 | f64 8 | u16 2 | pad 2 | u32 4
            assert_eq!(bytes.len(), 4 + 4 + 5 + 3 + 4 + 1 + 7 + 8 + 2 + 2 + 4);
            let mut r = CdrReader::new(&bytes).unwrap();
            assert_eq!(r.is_little_endian(), little);
            assert_eq!(r.string("s").unwrap(), "abcd");
            assert_eq!(r.u32("i").unwrap(), 9);
            assert_eq!(r.u8("b").unwrap(), 7);
            assert_eq!(r.f64("d").unwrap(), 1.5);
            assert_eq!(r.u16("h").unwrap(), 3);
            assert_eq!(r.u32("i").unwrap(), 11);
        }
    }

    #[test]
    fn big_endian_bytes_are_read_as_written_by_hand() {
        // 00 00 header, u32 0x01020304 big-endian, string "ab".
        let bytes = [0, 0, 0, 0, 1, 2, 3, 4, 0, 0, 0, 3, b'a', b'b', 0];
        let mut r = CdrReader::new(&bytes).unwrap();
        assert_eq!(r.u32("x").unwrap(), 0x0102_0304);
        assert_eq!(r.string("s").unwrap(), "ab");
    }

    #[test]
    fn empty_sequences_and_strings() {
        let mut w = CdrWriter::new(true);
        w.byte_sequence(&[]);
        w.string("");
        w.sequence_len(0);
        let bytes = w.finish();
        let mut r = CdrReader::new(&bytes).unwrap();
        assert!(r.byte_sequence("data").unwrap().is_empty());
        assert_eq!(r.string("s").unwrap(), "");
        assert_eq!(r.sequence_len(8, "fields").unwrap(), 0);
        // A zero-length string without NUL is accepted too.
        let mut r = CdrReader::new(&[0, 1, 0, 0, 0, 0, 0, 0]).unwrap();
        assert_eq!(r.string("s").unwrap(), "");
    }

    #[test]
    fn truncated_and_bogus_input_is_an_error_not_a_panic() {
        assert!(CdrReader::new(&[0, 1]).is_err());
        assert!(CdrReader::new(&[0, 9, 0, 0]).is_err());
        let mut r = CdrReader::new(&[0, 1, 0, 0, 0xff, 0xff, 0xff, 0x7f]).unwrap();
        let e = r.byte_sequence("data").unwrap_err();
        assert!(e.message.contains("cannot fit"), "{e}");
        let mut r = CdrReader::new(&[0, 1, 0, 0, 5, 0, 0, 0, b'a', b'b']).unwrap();
        assert!(r.string("frame_id").is_err());
        let mut r = CdrReader::new(&[0, 1, 0, 0, 1, 2]).unwrap();
        assert!(r.f64("x").is_err());
    }
}
