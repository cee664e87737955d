//! A small, complete reader and writer for NumPy `.npy` files.
//!
//! Reading accepts format versions 1.0, 2.0 and 3.0, C or Fortran order,
//! and the element types `f4`, `f8` (either byte order) and `u1`. Writing
//! produces version 1.0 (2.0 when the header needs it), C order,
//! little-endian, with the header padded to 64 bytes as NumPy does.

use std::path::{Path, PathBuf};

use crate::error::{Error, Result};
use crate::io::write_bytes_atomic;

const MAGIC: &[u8; 6] = b"\x93NUMPY";

/// The elements of an [`NpyArray`].
#[derive(Clone, Debug, PartialEq)]
pub enum NpyData {
    /// 32-bit floats (`<f4`).
    F32(Vec<f32>),
    /// 64-bit floats (`<f8`).
    F64(Vec<f64>),
    /// Bytes (`|u1`), e.g. image pixels.
    U8(Vec<u8>),
}

impl NpyData {
    fn len(&self) -> usize {
        match self {
            NpyData::F32(v) => v.len(),
            NpyData::F64(v) => v.len(),
            NpyData::U8(v) => v.len(),
        }
    }
}

/// An n-dimensional array in C (row-major) order, as read from or written
/// to a `.npy` file.
#[derive(Clone, Debug, PartialEq)]
pub struct NpyArray {
    shape: Vec<usize>,
    data: NpyData,
}

fn memory() -> PathBuf {
    PathBuf::from("<memory>")
}

fn npy_err(path: &Path, reason: impl Into<String>) -> Error {
    Error::Npy {
        path: path.to_path_buf(),
        reason: reason.into(),
    }
}

fn element_count(shape: &[usize]) -> Option<usize> {
    shape.iter().try_fold(1usize, |a, &d| a.checked_mul(d))
}

fn shape_text(shape: &[usize]) -> String {
    format!("{shape:?}")
}

impl NpyArray {
    /// An array from a shape and elements.
    ///
    /// # Errors
    /// [`Error::Shape`] when the element count does not match the shape.
    pub fn new(shape: Vec<usize>, data: NpyData) -> Result<Self> {
        let n = element_count(&shape).ok_or_else(|| {
            Error::shape(
                "npy array",
                "a shape whose size fits usize",
                shape_text(&shape),
            )
        })?;
        if n != data.len() {
            return Err(Error::shape(
                "npy array",
                format!("{n} elements for shape {}", shape_text(&shape)),
                format!("{} elements", data.len()),
            ));
        }
        Ok(NpyArray { shape, data })
    }

    /// A `float32` array.
    ///
    /// # Errors
    /// As [`NpyArray::new`].
    pub fn from_f32(shape: Vec<usize>, data: Vec<f32>) -> Result<Self> {
        NpyArray::new(shape, NpyData::F32(data))
    }

    /// A `float64` array.
    ///
    /// # Errors
    /// As [`NpyArray::new`].
    pub fn from_f64(shape: Vec<usize>, data: Vec<f64>) -> Result<Self> {
        NpyArray::new(shape, NpyData::F64(data))
    }

    /// A `uint8` array.
    ///
    /// # Errors
    /// As [`NpyArray::new`].
    pub fn from_u8(shape: Vec<usize>, data: Vec<u8>) -> Result<Self> {
        NpyArray::new(shape, NpyData::U8(data))
    }

    /// The shape.
    pub fn shape(&self) -> &[usize] {
        &self.shape
    }

    /// The elements.
    pub fn data(&self) -> &NpyData {
        &self.data
    }

    /// The NumPy type string written for this array (`<f4`, `<f8`, `|u1`).
    pub fn descr(&self) -> &'static str {
        match self.data {
            NpyData::F32(_) => "<f4",
            NpyData::F64(_) => "<f8",
            NpyData::U8(_) => "|u1",
        }
    }

    /// Shape and elements as `f32`; `f64` elements are rounded to `f32`.
    ///
    /// # Errors
    /// [`Error::Npy`] for a `u1` array.
    pub fn into_f32(self) -> Result<(Vec<usize>, Vec<f32>)> {
        match self.data {
            NpyData::F32(v) => Ok((self.shape, v)),
            NpyData::F64(v) => Ok((self.shape, v.into_iter().map(|x| x as f32).collect())),
            NpyData::U8(_) => Err(npy_err(&memory(), "expected a float array, found |u1")),
        }
    }

    /// Shape and elements of a `u1` array.
    ///
    /// # Errors
    /// [`Error::Npy`] for a float array.
    pub fn into_u8(self) -> Result<(Vec<usize>, Vec<u8>)> {
        match self.data {
            NpyData::U8(v) => Ok((self.shape, v)),
            _ => Err(npy_err(
                &memory(),
                format!("expected a |u1 array, found {}", self.descr()),
            )),
        }
    }

    /// The array in `.npy` format.
    pub fn to_bytes(&self) -> Vec<u8> {
        let mut out = self.header();
        match &self.data {
            NpyData::F32(v) => v
                .iter()
                .for_each(|x| out.extend_from_slice(&x.to_le_bytes())),
            NpyData::F64(v) => v
                .iter()
                .for_each(|x| out.extend_from_slice(&x.to_le_bytes())),
            NpyData::U8(v) => out.extend_from_slice(v),
        }
        out
    }

    fn header(&self) -> Vec<u8> {
        let shape = match self.shape.len() {
            1 => format!("({},)", self.shape[0]),
            _ => format!(
                "({})",
                self.shape
                    .iter()
                    .map(|d| d.to_string())
                    .collect::<Vec<_>>()
                    .join(", ")
            ),
        };
        let mut dict = format!(
            "{{'descr': '{}', 'fortran_order': False, 'shape': {shape}, }}",
            self.descr()
        );
        // Version 1.0 has a 2-byte length; fall back to 2.0 beyond it.
        let v1_total = (MAGIC.len() + 4 + dict.len() + 1).next_multiple_of(64);
        let (version, len_bytes) = if v1_total - MAGIC.len() - 4 <= u16::MAX as usize {
            (1u8, 2usize)
        } else {
            (2u8, 4usize)
        };
        let prefix = MAGIC.len() + 2 + len_bytes;
        let total = (prefix + dict.len() + 1).next_multiple_of(64);
        let pad = total - prefix - dict.len() - 1;
        dict.extend(std::iter::repeat_n(' ', pad));
        dict.push('\n');
        let mut out = Vec::with_capacity(total + self.data.len() * 8);
        out.extend_from_slice(MAGIC);
        out.extend_from_slice(&[version, 0]);
        if len_bytes == 2 {
            out.extend_from_slice(&(dict.len() as u16).to_le_bytes());
        } else {
            out.extend_from_slice(&(dict.len() as u32).to_le_bytes());
        }
        out.extend_from_slice(dict.as_bytes());
        out
    }

    /// Parses an array from `.npy` bytes.
    ///
    /// # Errors
    /// [`Error::Npy`] for a bad magic, an unsupported version or type, a
    /// malformed header, or data that is truncated or followed by extra
    /// bytes.
    pub fn from_bytes(bytes: &[u8]) -> Result<Self> {
        parse(bytes, &memory())
    }

    /// Reads a `.npy` file.
    ///
    /// # Errors
    /// [`Error::Io`] when it cannot be read; otherwise as
    /// [`NpyArray::from_bytes`], naming the file.
    pub fn read(path: impl AsRef<Path>) -> Result<Self> {
        let path = path.as_ref();
        let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
        parse(&bytes, path)
    }

    /// Writes a `.npy` file atomically.
    ///
    /// # Errors
    /// [`Error::Io`] when it cannot be written.
    pub fn write(&self, path: impl AsRef<Path>) -> Result<()> {
        let path = path.as_ref();
        let bytes = self.to_bytes();
        write_bytes_atomic(path, &bytes)
    }
}

#[derive(Clone, Copy, Debug, PartialEq)]
enum Kind {
    F32,
    F64,
    U8,
}

struct Header {
    kind: Kind,
    big_endian: bool,
    fortran: bool,
    shape: Vec<usize>,
}

fn parse(bytes: &[u8], path: &Path) -> Result<NpyArray> {
    let (text, end) = header_text(bytes, path)?;
    let header =
        parse_header(&text).map_err(|r| npy_err(path, format!("bad header {text:?}: {r}")))?;
    let body = &bytes[end..];
    check_body(&header, body.len(), path)?;
    let data = decode(&header, body);
    let data = if header.fortran && header.shape.len() > 1 {
        match data {
            NpyData::F32(v) => NpyData::F32(fortran_to_c(&v, &header.shape)),
            NpyData::F64(v) => NpyData::F64(fortran_to_c(&v, &header.shape)),
            NpyData::U8(v) => NpyData::U8(fortran_to_c(&v, &header.shape)),
        }
    } else {
        data
    };
    Ok(NpyArray {
        shape: header.shape,
        data,
    })
}

/// The header's text and where the data starts, after the magic number,
/// the version and the header length have been checked.
fn header_text(bytes: &[u8], path: &Path) -> Result<(String, usize)> {
    if bytes.len() < 10 || &bytes[..6] != MAGIC {
        return Err(npy_err(
            path,
            "not a .npy file (bad magic number or too short)",
        ));
    }
    let (major, minor) = (bytes[6], bytes[7]);
    let (len, start) = match major {
        1 => (u16::from_le_bytes([bytes[8], bytes[9]]) as usize, 10usize),
        2 | 3 => {
            if bytes.len() < 12 {
                return Err(npy_err(path, "truncated header length"));
            }
            let l = u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]);
            (l as usize, 12usize)
        }
        _ => {
            return Err(npy_err(
                path,
                format!("unsupported format version {major}.{minor}"),
            ))
        }
    };
    let end = start
        .checked_add(len)
        .filter(|&e| e <= bytes.len())
        .ok_or_else(|| {
            npy_err(
                path,
                format!(
                    "truncated header: needs {len} bytes, file has {}",
                    bytes.len() - start
                ),
            )
        })?;
    let raw = &bytes[start..end];
    let text: String = if major == 3 {
        std::str::from_utf8(raw)
            .map_err(|_| npy_err(path, "header is not valid UTF-8"))?
            .to_string()
    } else {
        raw.iter().map(|&b| b as char).collect()
    };
    Ok((text, end))
}

/// Checks that the data after the header holds exactly the header's shape.
fn check_body(header: &Header, body_len: usize, path: &Path) -> Result<()> {
    let count = element_count(&header.shape)
        .ok_or_else(|| npy_err(path, format!("shape {:?} is too large", header.shape)))?;
    let item = match header.kind {
        Kind::F32 => 4,
        Kind::F64 => 8,
        Kind::U8 => 1,
    };
    let need = count
        .checked_mul(item)
        .ok_or_else(|| npy_err(path, format!("shape {:?} is too large", header.shape)))?;
    if body_len < need {
        return Err(npy_err(
            path,
            format!(
                "data truncated: shape {:?} needs {need} bytes, found {}",
                header.shape, body_len
            ),
        ));
    }
    if body_len > need {
        return Err(npy_err(
            path,
            format!(
                "{} unexpected bytes after the data of shape {:?}",
                body_len - need,
                header.shape
            ),
        ));
    }
    Ok(())
}

/// The elements of `body` in the header's type and byte order (still in
/// the file's element order).
fn decode(header: &Header, body: &[u8]) -> NpyData {
    let be = header.big_endian;
    match header.kind {
        Kind::F32 => NpyData::F32(
            body.chunks_exact(4)
                .map(|c| {
                    let a = [c[0], c[1], c[2], c[3]];
                    if be {
                        f32::from_be_bytes(a)
                    } else {
                        f32::from_le_bytes(a)
                    }
                })
                .collect(),
        ),
        Kind::F64 => NpyData::F64(
            body.chunks_exact(8)
                .map(|c| {
                    let mut a = [0u8; 8];
                    a.copy_from_slice(c);
                    if be {
                        f64::from_be_bytes(a)
                    } else {
                        f64::from_le_bytes(a)
                    }
                })
                .collect(),
        ),
        Kind::U8 => NpyData::U8(body.to_vec()),
    }
}

/// Reorders column-major elements into row-major order.
fn fortran_to_c<T: Copy>(src: &[T], shape: &[usize]) -> Vec<T> {
    let n = src.len();
    let mut out = Vec::with_capacity(n);
    if n == 0 {
        return out;
    }
    let nd = shape.len();
    let mut fstride = vec![1usize; nd];
    for k in 1..nd {
        fstride[k] = fstride[k - 1] * shape[k - 1];
    }
    let mut idx = vec![0usize; nd];
    let mut off = 0usize;
    for _ in 0..n {
        out.push(src[off]);
        // Advance the C-order multi-index (last axis fastest).
        for k in (0..nd).rev() {
            idx[k] += 1;
            off += fstride[k];
            if idx[k] < shape[k] {
                break;
            }
            off -= fstride[k] * shape[k];
            idx[k] = 0;
        }
    }
    out
}

/// A tiny parser for the Python dict literal of a `.npy` header.
struct Lexer<'a> {
    s: &'a [u8],
    i: usize,
}

enum Value {
    Str(String),
    Bool(bool),
    Tuple(Vec<usize>),
}

impl<'a> Lexer<'a> {
    fn ws(&mut self) {
        while self.i < self.s.len() && (self.s[self.i] as char).is_ascii_whitespace() {
            self.i += 1;
        }
    }

    fn peek(&mut self) -> Option<u8> {
        self.ws();
        self.s.get(self.i).copied()
    }

    fn expect(&mut self, c: u8) -> Result<(), String> {
        match self.peek() {
            Some(x) if x == c => {
                self.i += 1;
                Ok(())
            }
            other => Err(format!(
                "expected '{}' at {}, found {}",
                c as char,
                self.i,
                other.map_or("end".to_string(), |x| format!("'{}'", x as char))
            )),
        }
    }

    fn string(&mut self) -> Result<String, String> {
        let q = self.peek().ok_or("expected a string, found end")?;
        if q != b'\'' && q != b'"' {
            return Err(format!("expected a string at {}", self.i));
        }
        self.i += 1;
        let start = self.i;
        while self.i < self.s.len() && self.s[self.i] != q {
            self.i += 1;
        }
        if self.i >= self.s.len() {
            return Err("unterminated string".into());
        }
        let v = String::from_utf8_lossy(&self.s[start..self.i]).into_owned();
        self.i += 1;
        Ok(v)
    }

    fn value(&mut self) -> Result<Value, String> {
        match self.peek() {
            Some(b'\'') | Some(b'"') => Ok(Value::Str(self.string()?)),
            Some(b'(') | Some(b'[') => {
                let close = if self.s[self.i] == b'(' { b')' } else { b']' };
                self.i += 1;
                let mut dims = Vec::new();
                loop {
                    match self.peek() {
                        Some(c) if c == close => {
                            self.i += 1;
                            break;
                        }
                        Some(c) if c.is_ascii_digit() => {
                            let start = self.i;
                            while self.i < self.s.len() && self.s[self.i].is_ascii_digit() {
                                self.i += 1;
                            }
                            let t = std::str::from_utf8(&self.s[start..self.i]).unwrap_or("");
                            dims.push(
                                t.parse::<usize>()
                                    .map_err(|e| format!("bad dimension {t}: {e}"))?,
                            );
                            if matches!(self.s.get(self.i), Some(b'L') | Some(b'l')) {
                                self.i += 1;
                            }
                            match self.peek() {
                                Some(b',') => self.i += 1,
                                Some(c) if c == close => {}
                                _ => return Err(format!("bad shape at {}", self.i)),
                            }
                        }
                        _ => return Err(format!("bad shape at {}", self.i)),
                    }
                }
                Ok(Value::Tuple(dims))
            }
            Some(_) => {
                let rest = &self.s[self.i..];
                if rest.starts_with(b"True") {
                    self.i += 4;
                    Ok(Value::Bool(true))
                } else if rest.starts_with(b"False") {
                    self.i += 5;
                    Ok(Value::Bool(false))
                } else {
                    Err(format!("unexpected value at {}", self.i))
                }
            }
            None => Err("expected a value, found end".into()),
        }
    }
}

fn parse_header(text: &str) -> Result<Header, String> {
    let mut lx = Lexer {
        s: text.as_bytes(),
        i: 0,
    };
    lx.expect(b'{')?;
    let (mut descr, mut fortran, mut shape) = (None, None, None);
    loop {
        if lx.peek() == Some(b'}') {
            lx.i += 1;
            break;
        }
        let key = lx.string()?;
        lx.expect(b':')?;
        let v = lx.value()?;
        match (key.as_str(), v) {
            ("descr", Value::Str(s)) => descr = Some(s),
            ("fortran_order", Value::Bool(b)) => fortran = Some(b),
            ("shape", Value::Tuple(t)) => shape = Some(t),
            (k @ ("descr" | "fortran_order" | "shape"), _) => {
                return Err(format!("key '{k}' has a value of the wrong type"))
            }
            _ => {} // unknown keys are ignored
        }
        match lx.peek() {
            Some(b',') => lx.i += 1,
            Some(b'}') => {}
            _ => return Err(format!("expected ',' or '}}' at {}", lx.i)),
        }
    }
    if lx.s[lx.i..].iter().any(|c| !c.is_ascii_whitespace()) {
        return Err("text after the header dict".into());
    }
    let descr = descr.ok_or("missing 'descr'")?;
    let fortran = fortran.ok_or("missing 'fortran_order'")?;
    let shape = shape.ok_or("missing 'shape'")?;
    let (order, ty) = match descr.as_bytes().first() {
        Some(b'<' | b'>' | b'|' | b'=') => (descr.as_bytes()[0], &descr[1..]),
        _ => (b'=', descr.as_str()),
    };
    let kind = match ty {
        "f4" => Kind::F32,
        "f8" => Kind::F64,
        "u1" => Kind::U8,
        _ => {
            return Err(format!(
                "unsupported dtype '{descr}' (supported: <f4, <f8, >f4, >f8, |u1)"
            ))
        }
    };
    let big_endian = match order {
        b'>' => true,
        b'=' => cfg!(target_endian = "big"),
        _ => false,
    };
    Ok(Header {
        kind,
        big_endian,
        fortran,
        shape,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn header_is_numpy_like() {
        let a = NpyArray::from_f32(vec![2, 3], vec![0.0; 6]).unwrap();
        let b = a.to_bytes();
        assert_eq!(&b[..8], b"\x93NUMPY\x01\x00");
        let hl = u16::from_le_bytes([b[8], b[9]]) as usize;
        assert_eq!((10 + hl) % 64, 0);
        let h = std::str::from_utf8(&b[10..10 + hl]).unwrap();
        assert!(h.starts_with("{'descr': '<f4', 'fortran_order': False, 'shape': (2, 3), }"));
        assert!(h.ends_with('\n'));
        let one = NpyArray::from_u8(vec![4], vec![1, 2, 3, 4])
            .unwrap()
            .to_bytes();
        assert!(String::from_utf8_lossy(&one).contains("'shape': (4,)"));
    }

    #[test]
    fn header_variants() {
        let h =
            parse_header("{\"shape\": [3L, 2], 'fortran_order': True, 'descr': '>f8',}").unwrap();
        assert_eq!(h.shape, [3, 2]);
        assert!(h.fortran && h.big_endian && h.kind == Kind::F64);
        let h = parse_header("{'descr': '|u1', 'fortran_order': False, 'shape': ()}  \n").unwrap();
        assert!(h.shape.is_empty());
        assert!(parse_header("{'descr': '<i4', 'fortran_order': False, 'shape': (1,)}").is_err());
        assert!(parse_header("{'descr': '<f4', 'shape': (1,)}").is_err());
        assert!(parse_header("{'descr': '<f4', 'fortran_order': 1, 'shape': (1,)}").is_err());
        assert!(parse_header("{'descr': '<f4', 'fortran_order': False, 'shape': (1,)} x").is_err());
        assert!(parse_header("{'descr': '<f4' 'fortran_order': False}").is_err());
    }

    #[test]
    fn fortran_order_is_reordered() {
        // Column-major [[0,1,2],[3,4,5]] is stored 0,3,1,4,2,5.
        let src = [0u8, 3, 1, 4, 2, 5];
        assert_eq!(fortran_to_c(&src, &[2, 3]), [0, 1, 2, 3, 4, 5]);
        // 3-D: shape (2,2,2), element (i,j,k) = 4i+2j+k.
        let mut f = vec![0u8; 8];
        for i in 0..2 {
            for j in 0..2 {
                for k in 0..2 {
                    f[i + 2 * j + 4 * k] = (4 * i + 2 * j + k) as u8;
                }
            }
        }
        assert_eq!(fortran_to_c(&f, &[2, 2, 2]), (0..8).collect::<Vec<u8>>());
    }
}
