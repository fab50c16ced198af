//! Numeric arrays from `.npz` archives and `.npy` files, read with npyz.
//!
//! BEAT2 motion files and SMPL-X model files mix dtypes (`f32`, `f64`, integers) and also hold
//! string entries (`gender`, `model`) that candle's npz reader rejects. Here every entry is
//! read by name, only when asked for, and converted to `f32` in C (row-major) order; string
//! and pickled-object entries are never touched unless requested, and then give
//! [`ArrayIssue::Dtype`].

use std::fs::File;
use std::io::{BufReader, Read};
use std::path::{Path, PathBuf};

use npyz::npz::NpzArchive;
use npyz::{DType, NpyFile, Order, TypeChar};

use super::{ArrayIssue, DataError};

/// A numeric array converted to `f32`, row-major.
#[derive(Clone, Debug, PartialEq)]
pub struct Array {
    /// Dimensions as stored (`[]` for a scalar).
    pub shape: Vec<usize>,
    /// `shape.iter().product()` values in C order.
    pub data: Vec<f32>,
}

impl Array {
    /// Checks the shape against a pattern (`None` = any size), e.g. `[None, Some(165)]`.
    pub fn check_shape(&self, key: &str, pattern: &[Option<usize>]) -> Result<(), ArrayIssue> {
        let fits = self.shape.len() == pattern.len()
            && self
                .shape
                .iter()
                .zip(pattern)
                .all(|(&d, p)| p.is_none_or(|p| p == d));
        if fits {
            return Ok(());
        }
        let dims: Vec<String> = pattern
            .iter()
            .map(|p| p.map_or_else(|| "N".to_owned(), |d| d.to_string()))
            .collect();
        Err(ArrayIssue::Shape {
            key: key.to_owned(),
            expected: format!("[{}]", dims.join(", ")),
            found: self.shape.clone(),
        })
    }

    /// Fails on the first NaN or infinity.
    pub fn check_finite(&self, key: &str) -> Result<(), ArrayIssue> {
        match self.data.iter().position(|v| !v.is_finite()) {
            Some(index) => Err(ArrayIssue::NonFinite {
                key: key.to_owned(),
                index,
                value: self.data[index],
            }),
            None => Ok(()),
        }
    }
}

/// An open `.npz` archive.
pub struct Npz {
    path: PathBuf,
    archive: NpzArchive<BufReader<File>>,
}

impl std::fmt::Debug for Npz {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Npz")
            .field("path", &self.path)
            .finish_non_exhaustive()
    }
}

impl Npz {
    /// Opens an archive (stored or deflate-compressed).
    ///
    /// # Errors
    /// [`DataError::Read`] if the file is missing or not a zip archive.
    pub fn open(path: impl AsRef<Path>) -> Result<Self, DataError> {
        let path = path.as_ref().to_path_buf();
        match NpzArchive::open(&path) {
            Ok(archive) => Ok(Self { path, archive }),
            Err(e) => Err(DataError::Read {
                path,
                reason: format!("not a readable npz archive: {e}"),
            }),
        }
    }

    /// The archive's path.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Names of all entries, in archive order.
    pub fn names(&self) -> Vec<String> {
        self.archive.array_names().map(str::to_owned).collect()
    }

    /// Reads entry `key` as `f32` (any float, integer or bool dtype, either memory order);
    /// `Ok(None)` if there is no such entry. Values are not checked for finiteness.
    pub fn get(&mut self, key: &str) -> Result<Option<Array>, ArrayIssue> {
        let read_err = |e: std::io::Error| ArrayIssue::Read {
            key: key.to_owned(),
            reason: e.to_string(),
        };
        match self.archive.by_name(key).map_err(read_err)? {
            Some(file) => read_numeric(file, key).map(Some),
            None => Ok(None),
        }
    }

    /// Reads a required entry, checks its shape against `pattern` (`None` = any size) and
    /// that every value is finite.
    pub fn require(&mut self, key: &str, pattern: &[Option<usize>]) -> Result<Array, ArrayIssue> {
        let array = self
            .get(key)?
            .ok_or_else(|| ArrayIssue::Missing(key.to_owned()))?;
        array.check_shape(key, pattern)?;
        array.check_finite(key)?;
        Ok(array)
    }

    /// Wraps an issue of one of this archive's entries into a [`DataError`] naming the file.
    pub fn error(&self, issue: ArrayIssue) -> DataError {
        DataError::Array {
            path: self.path.clone(),
            issue,
        }
    }
}

fn read_numeric<R: Read>(file: NpyFile<R>, key: &str) -> Result<Array, ArrayIssue> {
    let shape: Vec<usize> = file.shape().iter().map(|&d| d as usize).collect();
    let order = file.order();
    let dtype = file.dtype();
    let bad_dtype = || {
        let dtype = match &dtype {
            DType::Plain(ts) => ts.to_string(),
            other => other.descr(),
        };
        ArrayIssue::Dtype {
            key: key.to_owned(),
            dtype,
        }
    };
    let DType::Plain(ts) = &dtype else {
        return Err(bad_dtype());
    };
    let read_err = |e: std::io::Error| ArrayIssue::Read {
        key: key.to_owned(),
        reason: e.to_string(),
    };
    macro_rules! as_f32 {
        ($t:ty) => {
            file.into_vec::<$t>()
                .map_err(read_err)?
                .into_iter()
                .map(|v| v as f32)
                .collect()
        };
    }
    let data: Vec<f32> = match (ts.type_char(), ts.size_field()) {
        (TypeChar::Float, 4) => file.into_vec::<f32>().map_err(read_err)?,
        (TypeChar::Float, 8) => as_f32!(f64),
        (TypeChar::Int, 1) => as_f32!(i8),
        (TypeChar::Int, 2) => as_f32!(i16),
        (TypeChar::Int, 4) => as_f32!(i32),
        (TypeChar::Int, 8) => as_f32!(i64),
        (TypeChar::Uint, 1) => as_f32!(u8),
        (TypeChar::Uint, 2) => as_f32!(u16),
        (TypeChar::Uint, 4) => as_f32!(u32),
        (TypeChar::Uint, 8) => as_f32!(u64),
        (TypeChar::Bool, 1) => file
            .into_vec::<bool>()
            .map_err(read_err)?
            .into_iter()
            .map(|b| if b { 1.0 } else { 0.0 })
            .collect(),
        _ => return Err(bad_dtype()),
    };
    if shape.iter().try_fold(1usize, |n, &d| n.checked_mul(d)) != Some(data.len()) {
        return Err(ArrayIssue::Read {
            key: key.to_owned(),
            reason: format!("{} values for shape {shape:?}", data.len()),
        });
    }
    let data = if order == Order::Fortran && shape.len() > 1 {
        fortran_to_c(&data, &shape)
    } else {
        data
    };
    Ok(Array { shape, data })
}

/// Reorders column-major (Fortran) data into row-major order.
fn fortran_to_c(data: &[f32], shape: &[usize]) -> Vec<f32> {
    let mut out = Vec::with_capacity(data.len());
    let mut index = vec![0usize; shape.len()];
    for _ in 0..data.len() {
        // Fortran offset: the first index varies fastest.
        let (mut offset, mut stride) = (0, 1);
        for (i, &d) in index.iter().zip(shape) {
            offset += i * stride;
            stride *= d;
        }
        out.push(data[offset]);
        // Advance the C-order multi-index: the last index varies fastest.
        for k in (0..shape.len()).rev() {
            index[k] += 1;
            if index[k] < shape[k] {
                break;
            }
            index[k] = 0;
        }
    }
    out
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn fortran_order_is_transposed() {
        // [[0, 1, 2], [3, 4, 5]] stored column-major.
        let f = [0.0, 3.0, 1.0, 4.0, 2.0, 5.0];
        assert_eq!(
            fortran_to_c(&f, &[2, 3]),
            vec![0.0, 1.0, 2.0, 3.0, 4.0, 5.0]
        );
    }

    #[test]
    fn shape_patterns() {
        let a = Array {
            shape: vec![4, 165],
            data: vec![0.0; 660],
        };
        assert!(a.check_shape("poses", &[None, Some(165)]).is_ok());
        let err = a.check_shape("poses", &[None, Some(100)]).unwrap_err();
        assert_eq!(
            err.to_string(),
            "array `poses` has shape [4, 165], expected [N, 100]"
        );
    }
}
