//! NumPy `.npy` / `.npz` writing (and reading back, for tests and tools): the format the
//! field's Python tools load with `numpy.load`. An `.npz` is a zip of `.npy` members, stored
//! or deflate-compressed (`np.savez_compressed`). No zip64: members under 4 GiB.

use std::io::{Read, Write};

use crate::io::error::ReadError;

/// One array: `descr` is the NumPy dtype string (`<f4`, `<f2`, `<f8`, `|b1`, `<u4`, `|u1`...),
/// `data` its little-endian bytes in C order.
#[derive(Debug, Clone, PartialEq)]
pub struct NpyArray {
    pub name: String,
    pub descr: &'static str,
    pub shape: Vec<usize>,
    pub data: Vec<u8>,
}

impl NpyArray {
    pub fn f32(name: &str, shape: &[usize], v: &[f32]) -> NpyArray {
        NpyArray {
            name: name.into(),
            descr: "<f4",
            shape: shape.to_vec(),
            data: v.iter().flat_map(|x| x.to_le_bytes()).collect(),
        }
    }
    pub fn f64(name: &str, shape: &[usize], v: &[f64]) -> NpyArray {
        NpyArray {
            name: name.into(),
            descr: "<f8",
            shape: shape.to_vec(),
            data: v.iter().flat_map(|x| x.to_le_bytes()).collect(),
        }
    }
    pub fn f16(name: &str, shape: &[usize], v: &[f32]) -> NpyArray {
        let data = v
            .iter()
            .flat_map(|&x| half::f16::from_f32(x).to_le_bytes())
            .collect();
        NpyArray {
            name: name.into(),
            descr: "<f2",
            shape: shape.to_vec(),
            data,
        }
    }
    pub fn bool(name: &str, shape: &[usize], v: &[bool]) -> NpyArray {
        NpyArray {
            name: name.into(),
            descr: "|b1",
            shape: shape.to_vec(),
            data: v.iter().map(|&b| b as u8).collect(),
        }
    }
    pub fn u32(name: &str, shape: &[usize], v: &[u32]) -> NpyArray {
        NpyArray {
            name: name.into(),
            descr: "<u4",
            shape: shape.to_vec(),
            data: v.iter().flat_map(|x| x.to_le_bytes()).collect(),
        }
    }

    /// The `.npy` file (format 1.0, header padded to 64 bytes).
    pub fn to_npy(&self) -> Vec<u8> {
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
        let mut header = format!(
            "{{'descr': '{}', 'fortran_order': False, 'shape': {shape}, }}",
            self.descr
        );
        let unpadded = 10 + header.len() + 1;
        header.push_str(&" ".repeat((64 - unpadded % 64) % 64));
        header.push('\n');
        let mut out = Vec::with_capacity(10 + header.len() + self.data.len());
        out.extend_from_slice(b"\x93NUMPY\x01\x00");
        out.extend_from_slice(&(header.len() as u16).to_le_bytes());
        out.extend_from_slice(header.as_bytes());
        out.extend_from_slice(&self.data);
        out
    }
}

/// Why [`write_npz`] made no archive.
#[derive(Debug, thiserror::Error)]
pub enum NpzWriteError {
    /// Deflate failed (its message, the I/O error kept as the source).
    #[error("{0}")]
    Deflate(#[source] std::io::Error),
    /// A member past plain zip's 32-bit sizes and offsets.
    #[error("array `{0}` is over 4 GiB (zip64 is not supported)")]
    ArrayTooLarge(String),
    /// The archive past plain zip's 32-bit offsets or 16-bit member count.
    #[error("the archive is over 4 GiB or 65,535 arrays ({arrays} arrays, central directory at byte {offset}): zip64 is not supported")]
    ArchiveTooLarge { arrays: usize, offset: usize },
}

/// Writes arrays as an `.npz` (deflate when `compress`, like `np.savez_compressed`).
pub fn write_npz(arrays: &[NpyArray], compress: bool) -> Result<Vec<u8>, NpzWriteError> {
    let mut out = Vec::new();
    let mut central = Vec::new();
    for a in arrays {
        let raw = a.to_npy();
        let crc = crc32fast::hash(&raw);
        let body = if compress {
            let mut e =
                flate2::write::DeflateEncoder::new(Vec::new(), flate2::Compression::default());
            e.write_all(&raw).map_err(NpzWriteError::Deflate)?;
            e.finish().map_err(NpzWriteError::Deflate)?
        } else {
            raw.clone()
        };
        if body.len() > u32::MAX as usize
            || raw.len() > u32::MAX as usize
            || out.len() > u32::MAX as usize
        {
            return Err(NpzWriteError::ArrayTooLarge(a.name.clone()));
        }
        let name = format!("{}.npy", a.name);
        let method: u16 = if compress { 8 } else { 0 };
        let offset = out.len() as u32;
        // Shared fields of the local and central headers: version 2.0, no flags, method,
        // time 0, date 1980-01-01, crc, sizes, name length.
        let mut common = Vec::new();
        common.extend_from_slice(&20u16.to_le_bytes());
        common.extend_from_slice(&0u16.to_le_bytes());
        common.extend_from_slice(&method.to_le_bytes());
        common.extend_from_slice(&0u16.to_le_bytes());
        common.extend_from_slice(&0x21u16.to_le_bytes());
        common.extend_from_slice(&crc.to_le_bytes());
        common.extend_from_slice(&(body.len() as u32).to_le_bytes());
        common.extend_from_slice(&(raw.len() as u32).to_le_bytes());
        common.extend_from_slice(&(name.len() as u16).to_le_bytes());
        out.extend_from_slice(&0x04034b50u32.to_le_bytes());
        out.extend_from_slice(&common);
        out.extend_from_slice(&0u16.to_le_bytes()); // extra length
        out.extend_from_slice(name.as_bytes());
        out.extend_from_slice(&body);
        central.extend_from_slice(&0x02014b50u32.to_le_bytes());
        central.extend_from_slice(&20u16.to_le_bytes()); // made by
        central.extend_from_slice(&common);
        central.extend_from_slice(&[0u8; 12]); // extra, comment, disk, internal, external (2+2+2+2+4)
        central.extend_from_slice(&offset.to_le_bytes());
        central.extend_from_slice(name.as_bytes());
    }
    let end = end_of_central_directory(arrays.len(), central.len(), out.len())?;
    out.extend_from_slice(&central);
    out.extend_from_slice(&end);
    Ok(out)
}

/// The end-of-central-directory record for `n` members whose directory of `cd_len` bytes
/// starts at `cd_offset`. Plain zip holds 32-bit offsets and 16-bit counts: past those the
/// archive needs zip64, which this writer does not do, so it says so instead of writing a
/// truncated offset (an archive no reader can open).
fn end_of_central_directory(
    n: usize,
    cd_len: usize,
    cd_offset: usize,
) -> Result<Vec<u8>, NpzWriteError> {
    let (Ok(n16), Ok(len32), Ok(off32)) = (
        u16::try_from(n),
        u32::try_from(cd_len),
        u32::try_from(cd_offset),
    ) else {
        return Err(NpzWriteError::ArchiveTooLarge {
            arrays: n,
            offset: cd_offset,
        });
    };
    let mut out = Vec::with_capacity(22);
    out.extend_from_slice(&0x06054b50u32.to_le_bytes());
    out.extend_from_slice(&[0u8; 4]);
    out.extend_from_slice(&n16.to_le_bytes());
    out.extend_from_slice(&n16.to_le_bytes());
    out.extend_from_slice(&len32.to_le_bytes());
    out.extend_from_slice(&off32.to_le_bytes());
    out.extend_from_slice(&0u16.to_le_bytes());
    Ok(out)
}

/// The reader's errors: it is handed bytes, not a file, so they name none
/// ([`ReadError::path`] is empty).
fn corrupt(msg: impl Into<String>) -> ReadError {
    ReadError::corrupt("", msg)
}

/// Reads the members of an `.npz` written by [`write_npz`] or NumPy (stored or deflate). A
/// truncated archive or member, a member that does not inflate (inflate's error as the source),
/// a CRC mismatch, a zip method other than stored or deflate and a member that is not a `.npy`
/// are [`Corrupt`](crate::io::ReadErrorKind::Corrupt); a dtype it does not know is
/// [`Shape`](crate::io::ReadErrorKind::Shape).
pub fn read_npz(b: &[u8]) -> Result<Vec<NpyArray>, ReadError> {
    let mut out = Vec::new();
    let mut i = 0usize;
    let u16at = |i: usize| -> Result<u16, ReadError> {
        b.get(i..i + 2)
            .map(|s| u16::from_le_bytes([s[0], s[1]]))
            .ok_or_else(|| corrupt("truncated zip"))
    };
    let u32at = |i: usize| -> Result<u32, ReadError> {
        b.get(i..i + 4)
            .map(|s| u32::from_le_bytes([s[0], s[1], s[2], s[3]]))
            .ok_or_else(|| corrupt("truncated zip"))
    };
    while u32at(i)? == 0x04034b50 {
        let method = u16at(i + 8)?;
        let (crc, csize) = (u32at(i + 14)?, u32at(i + 18)? as usize);
        let (nlen, xlen) = (u16at(i + 26)? as usize, u16at(i + 28)? as usize);
        let name = std::str::from_utf8(
            b.get(i + 30..i + 30 + nlen)
                .ok_or_else(|| corrupt("truncated zip"))?,
        )
        .map_err(|_| corrupt("bad member name"))?;
        let start = i + 30 + nlen + xlen;
        let body = b
            .get(start..start + csize)
            .ok_or_else(|| corrupt("truncated zip member"))?;
        let raw = match method {
            0 => body.to_vec(),
            8 => {
                let mut v = Vec::new();
                flate2::read::DeflateDecoder::new(body)
                    .read_to_end(&mut v)
                    .map_err(|e| corrupt(format!("`{name}`: {e}")).with_source(e))?;
                v
            }
            m => {
                return Err(corrupt(format!(
                    "`{name}`: zip method {m} is not supported"
                )))
            }
        };
        if crc32fast::hash(&raw) != crc {
            return Err(corrupt(format!("`{name}`: CRC mismatch")));
        }
        out.push(parse_npy(name.trim_end_matches(".npy"), &raw)?);
        i = start + csize;
    }
    Ok(out)
}

fn parse_npy(name: &str, raw: &[u8]) -> Result<NpyArray, ReadError> {
    if !raw.starts_with(b"\x93NUMPY") || raw.len() < 10 {
        return Err(corrupt(format!("`{name}` is not a .npy")));
    }
    let hlen = u16::from_le_bytes([raw[8], raw[9]]) as usize;
    let header = std::str::from_utf8(
        raw.get(10..10 + hlen)
            .ok_or_else(|| corrupt("truncated header"))?,
    )
    .map_err(|_| corrupt("bad header"))?;
    let descr_at = header
        .find("'descr': '")
        .ok_or_else(|| corrupt("no descr"))?
        + 10;
    let descr_s = &header[descr_at
        ..header[descr_at..]
            .find('\'')
            .map(|j| descr_at + j)
            .ok_or_else(|| corrupt("bad descr"))?];
    let descr = [
        "<f2", "<f4", "<f8", "|b1", "<u4", "|u1", "<i4", "<i8", "<u2",
    ]
    .into_iter()
    .find(|d| *d == descr_s)
    .ok_or_else(|| ReadError::shape("", format!("dtype {descr_s}")))?;
    let sh_at = header
        .find("'shape': (")
        .ok_or_else(|| corrupt("no shape"))?
        + 10;
    let sh = &header[sh_at
        ..sh_at
            + header[sh_at..]
                .find(')')
                .ok_or_else(|| corrupt("bad shape"))?];
    let shape = sh
        .split(',')
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .map(|s| s.parse().map_err(|_| corrupt(format!("shape {sh}"))))
        .collect::<Result<_, ReadError>>()?;
    Ok(NpyArray {
        name: name.into(),
        descr,
        shape,
        data: raw[10 + hlen..].to_vec(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn npz_round_trips_stored_and_deflated() {
        let a = vec![
            NpyArray::f32("points", &[2, 3], &[1.0, 2.0, 3.0, 4.0, 5.0, f32::NAN]),
            NpyArray::bool("mask", &[6], &[true, false, true, true, false, false]),
            NpyArray::f16("half", &[2], &[0.5, 1e-3]),
        ];
        for compress in [false, true] {
            let z = write_npz(&a, compress).unwrap();
            let back = read_npz(&z).unwrap();
            assert_eq!(back.len(), 3);
            assert_eq!(back[1], a[1]);
            assert_eq!(back[0].shape, vec![2, 3]);
            assert_eq!(back[0].data, a[0].data);
            assert_eq!(back[2].descr, "<f2");
        }
        let npy = a[1].to_npy();
        assert_eq!(
            (npy.len() - 6) % 64,
            0,
            "header padded to a multiple of 64 bytes, then the data"
        );
        // A flipped byte inside the first member's data: CRC (or inflate) catches it.
        let mut z = write_npz(&a, true).unwrap();
        z[30 + "points.npy".len() + 5] ^= 0xff;
        assert!(read_npz(&z).is_err());
    }
}

/// Which [`ReadErrorKind`](crate::io::ReadErrorKind) each failure of [`read_npz`] is.
#[cfg(test)]
mod read_errors {
    use std::error::Error as _;

    use super::*;
    use crate::io::ReadErrorKind;

    fn points() -> [NpyArray; 1] {
        [NpyArray::f32(
            "points",
            &[2, 3],
            &[1.0, 2.0, 3.0, 4.0, 5.0, 6.0],
        )]
    }

    #[test]
    fn truncated_or_damaged_archives_are_corrupt() {
        let z = write_npz(&points(), false).unwrap();
        // Cut inside the member: nothing underneath, no file to name.
        let e = read_npz(&z[..z.len() / 2]).unwrap_err();
        assert_eq!((e.kind(), e.path()), (ReadErrorKind::Corrupt, ""));
        assert!(e.source().is_none());
        assert_eq!(e.to_string(), "truncated zip member");
        // A flipped byte in a stored member's data: the CRC.
        let mut bad = z.clone();
        bad[30 + "points.npy".len() + 70] ^= 0xff;
        let e = read_npz(&bad).unwrap_err();
        assert_eq!(e.kind(), ReadErrorKind::Corrupt);
        assert_eq!(e.to_string(), "`points.npy`: CRC mismatch");
        // A deflated member whose stream is garbage: inflate's error underneath.
        let mut z = write_npz(&points(), true).unwrap();
        let start = 30 + "points.npy".len();
        z[start] = 0xff; // the first block's type 3, which deflate does not have
        let e = read_npz(&z).unwrap_err();
        assert_eq!(e.kind(), ReadErrorKind::Corrupt);
        let io = e.source().and_then(|s| s.downcast_ref::<std::io::Error>());
        let io = io.expect("inflate's error");
        assert_eq!(e.to_string(), format!("`points.npy`: {io}"));
    }

    #[test]
    fn an_unknown_dtype_is_shape() {
        let mut a = points();
        a[0].descr = "<c8";
        let e = read_npz(&write_npz(&a, false).unwrap()).unwrap_err();
        assert_eq!((e.kind(), e.path()), (ReadErrorKind::Shape, ""));
        assert_eq!(e.to_string(), "dtype <c8");
    }
}

#[cfg(test)]
mod zip_limits {
    use super::*;

    #[test]
    fn an_archive_past_4_gib_is_refused_not_truncated() {
        assert_eq!(end_of_central_directory(3, 150, 1000).unwrap().len(), 22);
        let five_gib = 5usize << 30;
        let e = end_of_central_directory(3, 150, five_gib)
            .unwrap_err()
            .to_string();
        assert!(e.contains("over 4 GiB") && e.contains("zip64"), "{e}");
        assert!(end_of_central_directory(70_000, 150, 1000).is_err());
    }
}
