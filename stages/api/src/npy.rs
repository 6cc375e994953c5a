//! NumPy `.npy` (format version 1.0) for the numeric arrays stages exchange, so that every large
//! payload opens with `numpy.load` without this project. Little-endian, C order.
//!
//! Written by hand rather than with a crate: the format is a 10-byte preamble plus a Python
//! dict literal, and the maintained crates pull in `ndarray` for what is a header and a slice.

use std::fmt::Write as _;

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum NpyError {
    #[error("not a .npy file (bad magic bytes)")]
    BadMagic,
    #[error("unsupported .npy header: {0}")]
    BadHeader(String),
    #[error("array has dtype {found}, expected {expected}")]
    WrongDtype { found: String, expected: &'static str },
    #[error("array data is {found} bytes, the header implies {expected}")]
    WrongLength { found: usize, expected: usize },
}

/// An element type that can be stored in a `.npy` file.
pub trait Element: bytemuck::Pod + Sized {
    const DESCR: &'static str;
    fn write_le(self, out: &mut Vec<u8>);
    fn read_le(bytes: &[u8]) -> Self;
}

macro_rules! element {
    ($t:ty, $descr:expr) => {
        impl Element for $t {
            const DESCR: &'static str = $descr;
            fn write_le(self, out: &mut Vec<u8>) {
                out.extend_from_slice(&self.to_le_bytes());
            }
            fn read_le(bytes: &[u8]) -> Self {
                <$t>::from_le_bytes(bytes.try_into().expect("element-sized chunk"))
            }
        }
    };
}
element!(f64, "<f8");
element!(f32, "<f4");
element!(u16, "<u2");
element!(u32, "<u4");
element!(i64, "<i8");
element!(u8, "|u1");

/// A C-ordered array with its shape.
#[derive(Clone, Debug, PartialEq)]
pub struct Array<T> {
    pub shape: Vec<usize>,
    pub data: Vec<T>,
}

impl<T: Element> Array<T> {
    pub fn new(shape: Vec<usize>, data: Vec<T>) -> Array<T> {
        assert_eq!(shape.iter().product::<usize>(), data.len(), "shape does not match data length");
        Array { shape, data }
    }
}

pub fn encode<T: Element>(array: &Array<T>) -> Vec<u8> {
    encode_slice(&array.shape, &array.data)
}

/// An array's `.npy` bytes from its shape and data, without owning them (no copy to encode).
pub fn encode_slice<T: Element>(array_shape: &[usize], data: &[T]) -> Vec<u8> {
    debug_assert_eq!(array_shape.iter().product::<usize>(), data.len(), "shape and data agree");
    let mut out = header_bytes::<T>(array_shape);
    out.reserve_exact(std::mem::size_of_val(data));
    extend_le(&mut out, data);
    out
}

/// The header of a `.npy` file: its shape, and where the elements start.
#[derive(Debug, Clone, PartialEq)]
pub struct Header {
    pub shape: Vec<usize>,
    pub data_offset: usize,
}

/// Reads and checks the header (dtype `T`, C order, data length).
pub fn header<T: Element>(bytes: &[u8]) -> Result<Header, NpyError> {
    if bytes.len() < 10 || &bytes[..6] != b"\x93NUMPY" {
        return Err(NpyError::BadMagic);
    }
    let (header_len, start) = match bytes[6] {
        1 => (u16::from_le_bytes([bytes[8], bytes[9]]) as usize, 10),
        2 | 3 if bytes.len() >= 12 => (u32::from_le_bytes(bytes[8..12].try_into().unwrap()) as usize, 12),
        v => return Err(NpyError::BadHeader(format!("format version {v}"))),
    };
    let header = bytes
        .get(start..start + header_len)
        .and_then(|h| std::str::from_utf8(h).ok())
        .ok_or_else(|| NpyError::BadHeader("truncated header".into()))?;
    let descr = dict_value(header, "descr")?.trim_matches('\'').to_string();
    if descr != T::DESCR {
        return Err(NpyError::WrongDtype { found: descr, expected: T::DESCR });
    }
    if dict_value(header, "fortran_order")? != "False" {
        return Err(NpyError::BadHeader("Fortran-ordered arrays are not supported".into()));
    }
    let shape = parse_shape(dict_value(header, "shape")?)?;
    let data_offset = start + header_len;
    let found = bytes.len() - data_offset;
    let expected = shape
        .iter()
        .try_fold(std::mem::size_of::<T>(), |n, &d| n.checked_mul(d))
        .ok_or_else(|| NpyError::BadHeader(format!("shape {shape:?} overflows")))?;
    if found != expected {
        return Err(NpyError::WrongLength { found, expected });
    }
    Ok(Header { shape, data_offset })
}

pub fn decode<T: Element>(bytes: &[u8]) -> Result<Array<T>, NpyError> {
    let header = header::<T>(bytes)?;
    let data = bytes[header.data_offset..].chunks_exact(std::mem::size_of::<T>()).map(T::read_le).collect();
    Ok(Array { shape: header.shape, data })
}

/// An array read in place: the elements borrow the file's bytes when they are aligned and the
/// machine is little-endian (always, for the store's 64-byte-aligned headers on x86-64 and
/// aarch64), and are a decoded copy otherwise. Cloning a borrowed view copies no elements.
#[derive(Clone)]
pub struct ArrayView<'a, T: Element> {
    pub shape: Vec<usize>,
    data: std::borrow::Cow<'a, [T]>,
    file: &'a crate::FileData,
    data_offset: usize,
}

impl<'a, T: Element> ArrayView<'a, T> {
    pub fn data(&self) -> &[T] {
        &self.data
    }

    /// The number of elements per index of the first axis (one setting, one angle…).
    pub fn row_len(&self) -> usize {
        self.shape.iter().skip(1).product()
    }

    /// Rows `rows` of the first axis.
    pub fn rows(&self, rows: std::ops::Range<usize>) -> &[T] {
        let n = self.row_len();
        &self.data[rows.start * n..rows.end * n]
    }

    /// Gives back the resident pages of rows a stage is done with (see
    /// [`crate::FileData::release`]); the view stays valid.
    pub fn release_rows(&self, rows: std::ops::Range<usize>) {
        if matches!(self.data, std::borrow::Cow::Borrowed(_)) {
            let bytes = self.row_len() * std::mem::size_of::<T>();
            self.file.release(self.data_offset + rows.start * bytes..self.data_offset + rows.end * bytes);
        }
    }

    /// The elements, borrowed from the file for as long as it lives (or owned, see above).
    pub fn into_cow(self) -> std::borrow::Cow<'a, [T]> {
        self.data
    }

    pub fn into_owned(self) -> Array<T> {
        Array { shape: self.shape, data: self.data.into_owned() }
    }
}

impl<T: Element> std::ops::Deref for ArrayView<'_, T> {
    type Target = [T];
    fn deref(&self) -> &[T] {
        &self.data
    }
}

/// Views the array in `file` (see [`ArrayView`]).
pub fn view<T: Element>(file: &crate::FileData) -> Result<ArrayView<'_, T>, NpyError> {
    let bytes = file.as_bytes();
    let header = header::<T>(bytes)?;
    let raw = &bytes[header.data_offset..];
    let data = match bytemuck::try_cast_slice::<u8, T>(raw) {
        Ok(slice) if cfg!(target_endian = "little") => std::borrow::Cow::Borrowed(slice),
        _ => std::borrow::Cow::Owned(raw.chunks_exact(std::mem::size_of::<T>()).map(T::read_le).collect()),
    };
    Ok(ArrayView { shape: header.shape, data, file, data_offset: header.data_offset })
}

/// The `.npy` header for `shape` (padded so the data starts at a multiple of 64 bytes).
pub fn header_bytes<T: Element>(array_shape: &[usize]) -> Vec<u8> {
    let mut shape = String::from("(");
    for dim in array_shape {
        write!(shape, "{dim}, ").unwrap();
    }
    if array_shape.len() > 1 {
        shape.truncate(shape.len() - 1);
        shape.pop();
    } else if array_shape.len() == 1 {
        shape.pop();
    }
    shape.push(')');
    let mut header = format!("{{'descr': '{}', 'fortran_order': False, 'shape': {}, }}", T::DESCR, shape);
    // The preamble (10 bytes) plus header must be a multiple of 64, the header ending in '\n'.
    let total = (10 + header.len() + 1).div_ceil(64) * 64;
    header.extend(std::iter::repeat_n(' ', total - 10 - header.len() - 1));
    header.push('\n');
    let mut out = Vec::with_capacity(total);
    out.extend_from_slice(b"\x93NUMPY\x01\x00");
    out.extend_from_slice(&(header.len() as u16).to_le_bytes());
    out.extend_from_slice(header.as_bytes());
    out
}

/// Appends elements in `.npy` (little-endian) byte order.
pub fn extend_le<T: Element>(out: &mut Vec<u8>, data: &[T]) {
    if cfg!(target_endian = "little") {
        out.extend_from_slice(bytemuck::cast_slice(data));
    } else {
        for &value in data {
            value.write_le(out);
        }
    }
}

fn dict_value<'h>(header: &'h str, key: &str) -> Result<&'h str, NpyError> {
    let missing = || NpyError::BadHeader(format!("no '{key}' in header"));
    let at = header.find(&format!("'{key}':")).ok_or_else(missing)? + key.len() + 3;
    let rest = header[at..].trim_start();
    let end = if rest.starts_with('(') {
        rest.find(')').ok_or_else(missing)? + 1
    } else {
        rest.find([',', '}']).ok_or_else(missing)?
    };
    Ok(rest[..end].trim())
}

fn parse_shape(text: &str) -> Result<Vec<usize>, NpyError> {
    text.trim_matches(|c| c == '(' || c == ')')
        .split(',')
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .map(|s| s.parse().map_err(|_| NpyError::BadHeader(format!("bad shape {text}"))))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn header_matches_numpy_byte_for_byte() {
        // Bytes numpy 1.26 writes for np.save(f, np.array([[1.0, 2.0, 3.0]])).
        let bytes = encode(&Array::new(vec![1, 3], vec![1.0f64, 2.0, 3.0]));
        let expected_header = "{'descr': '<f8', 'fortran_order': False, 'shape': (1, 3), }";
        let header = std::str::from_utf8(&bytes[10..10 + 118]).unwrap();
        assert!(header.starts_with(expected_header), "{header}");
        assert_eq!(bytes.len(), 128 + 24);
        assert_eq!(bytes[8], 118);
    }

    #[test]
    fn one_dimensional_shape_keeps_the_trailing_comma() {
        let bytes = encode(&Array::new(vec![4], vec![1u16, 2, 3, 4]));
        let header = String::from_utf8_lossy(&bytes[10..]).to_string();
        assert!(header.contains("'shape': (4,), }"), "{header}");
    }

    #[test]
    fn roundtrip_and_wrong_dtype() {
        let array = Array::new(vec![2, 2, 2], (0..8).map(|i| i as f32 * 0.5).collect());
        let bytes = encode(&array);
        assert_eq!(decode::<f32>(&bytes).unwrap(), array);
        assert!(matches!(decode::<f64>(&bytes), Err(NpyError::WrongDtype { .. })));
        assert_eq!(
            decode::<f32>(&bytes[..bytes.len() - 1]).unwrap_err(),
            NpyError::WrongLength { found: 31, expected: 32 }
        );
        let scalar = encode(&Array::new(vec![], vec![7i64]));
        assert_eq!(decode::<i64>(&scalar).unwrap().data, vec![7]);
    }
}
