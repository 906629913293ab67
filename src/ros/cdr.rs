//! OMG CDR, the wire format of ROS 2 messages (`message_encoding = "cdr"` in MCAP), through
//! the `cdr-encoding` crate (RustDDS's serde implementation of plain CDR: every primitive
//! aligned to its size, strings and sequences with a u32 length, fixed arrays without one).
//! Messages are structs deriving serde; this module adds what the crate leaves to its caller:
//! the 4-byte encapsulation header that names the byte order (`00 01` little-endian, `00 00`
//! big-endian; alignment counts from the end of it), and strings checked as strictly as a
//! ROS 2 writer writes them.

use byteorder::{BigEndian, LittleEndian};
use serde::{Deserialize, Deserializer, Serialize};

/// Why a CDR message could not be decoded: which message, and what the decoder reports.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("CDR {what}: {message}")]
pub struct CdrError {
    pub what: &'static str,
    pub message: String,
}

/// Decodes a whole message (`what` names it in errors), header included. Bytes after the
/// fields of `T` are ignored, so a struct may declare only a prefix of a message.
pub fn decode<'a, T: Deserialize<'a>>(bytes: &'a [u8], what: &'static str) -> Result<T, CdrError> {
    let error = |message: String| CdrError { what, message };
    let Some((header, body)) = bytes.split_first_chunk::<4>() else {
        return Err(error(format!(
            "{} bytes, shorter than the 4-byte encapsulation header",
            bytes.len()
        )));
    };
    let decoded = match header {
        [0, 1, _, _] => cdr_encoding::from_bytes::<T, LittleEndian>(body),
        [0, 0, _, _] => cdr_encoding::from_bytes::<T, BigEndian>(body),
        [a, b, _, _] => {
            return Err(error(format!(
                "encapsulation {a:02x} {b:02x} is not plain CDR (00 00 big-endian or 00 01 little-endian)"
            )))
        }
    };
    decoded.map(|(v, _)| v).map_err(|e| error(e.to_string()))
}

/// Encodes a message with its encapsulation header.
pub fn encode<T: Serialize>(value: &T, little: bool) -> Vec<u8> {
    let mut out = vec![0, little as u8, 0, 0];
    let written = if little {
        cdr_encoding::to_writer::<T, LittleEndian, _>(&mut out, value)
    } else {
        cdr_encoding::to_writer::<T, BigEndian, _>(&mut out, value)
    };
    written.expect("ccl's messages have known lengths and encode into memory");
    out
}

/// `deserialize_with` for string fields: a u32 length that counts the terminating NUL, then
/// UTF-8 bytes and the NUL (an empty string may come as length 0 without it). The crate's own
/// string decoding drops the last byte whatever it is; this refuses a string without its NUL.
pub fn string<'de, D: Deserializer<'de>>(d: D) -> Result<String, D::Error> {
    use serde::de::Error;
    // A CDR string has the layout of a byte sequence.
    let bytes: &[u8] = serde_bytes::deserialize(d)?;
    let text = match bytes.split_last() {
        Some((0, text)) => text,
        Some(_) => return Err(D::Error::custom("string without its NUL")),
        None => &[],
    };
    std::str::from_utf8(text)
        .map(str::to_string)
        .map_err(|_| D::Error::custom("string is not UTF-8"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Debug, PartialEq, Serialize, Deserialize)]
    struct Mixed {
        #[serde(deserialize_with = "string")]
        s: String,
        i: u32,
        b: u8,
        d: f64,
        h: u16,
        j: u32,
    }

    #[test]
    fn alignment_counts_from_after_the_header() {
        let value = Mixed {
            s: "abcd".into(), // odd length with its NUL: the u32 after it needs padding
            i: 9,
            b: 7,
            d: 1.5,
            h: 3,
            j: 11,
        };
        for little in [true, false] {
            let bytes = encode(&value, little);
            // header 4 | len 4 | "abcd\0" 5 | pad 3 | u32 4 | u8 1 | pad 7 | f64 8 | u16 2 | pad 2 | u32 4
            assert_eq!(bytes.len(), 4 + 4 + 5 + 3 + 4 + 1 + 7 + 8 + 2 + 2 + 4);
            assert_eq!(bytes[..4], [0, little as u8, 0, 0]);
            assert_eq!(decode::<Mixed>(&bytes, "mixed").unwrap(), value);
        }
    }

    #[test]
    fn big_endian_bytes_are_read_as_written_by_hand() {
        #[derive(Deserialize)]
        struct T {
            x: u32,
            #[serde(deserialize_with = "string")]
            s: String,
        }
        // 00 00 header, u32 0x01020304 big-endian, string "ab".
        let bytes = [0, 0, 0, 0, 1, 2, 3, 4, 0, 0, 0, 3, b'a', b'b', 0];
        let t: T = decode(&bytes, "t").unwrap();
        assert_eq!((t.x, t.s.as_str()), (0x0102_0304, "ab"));
    }

    #[derive(Debug, PartialEq, Serialize, Deserialize)]
    struct Sequences<'a> {
        #[serde(borrow, with = "serde_bytes")]
        data: &'a [u8],
        #[serde(deserialize_with = "string")]
        s: String,
        v: Vec<u64>,
    }

    #[test]
    fn empty_sequences_and_strings() {
        let value = Sequences {
            data: &[],
            s: String::new(),
            v: vec![],
        };
        let bytes = encode(&value, true);
        assert_eq!(decode::<Sequences>(&bytes, "seq").unwrap(), value);
        // A zero-length string without NUL is accepted too.
        #[derive(Deserialize)]
        struct S {
            #[serde(deserialize_with = "string")]
            s: String,
        }
        assert_eq!(decode::<S>(&[0, 1, 0, 0, 0, 0, 0, 0], "s").unwrap().s, "");
    }

    #[test]
    fn truncated_and_bogus_input_is_an_error_not_a_panic() {
        #[derive(Debug, Deserialize)]
        struct S {
            #[serde(deserialize_with = "string")]
            _s: String,
        }
        let e = decode::<S>(&[0, 1], "s").unwrap_err();
        assert!(e.to_string().contains("encapsulation header"), "{e}");
        let e = decode::<S>(&[0, 9, 0, 0], "s").unwrap_err();
        assert!(e.message.contains("not plain CDR"), "{e}");
        // A byte sequence whose count runs past the message.
        let e = decode::<Sequences>(&[0, 1, 0, 0, 0xff, 0xff, 0xff, 0x7f], "seq").unwrap_err();
        assert!(e.message.contains("end of input"), "{e}");
        // A string without its NUL, a string cut short, a truncated f64.
        let e = decode::<S>(&[0, 1, 0, 0, 2, 0, 0, 0, b'a', b'b'], "frame").unwrap_err();
        assert_eq!(e.to_string(), "CDR frame: string without its NUL");
        assert!(decode::<S>(&[0, 1, 0, 0, 5, 0, 0, 0, b'a', b'b'], "s").is_err());
        assert!(decode::<f64>(&[0, 1, 0, 0, 1, 2], "x").is_err());
        // A sequence claiming 2³¹ elements allocates nothing up front and ends at the data.
        assert!(decode::<Vec<u64>>(&[0, 1, 0, 0, 0, 0, 0, 0x80, 1], "v").is_err());
    }
}
