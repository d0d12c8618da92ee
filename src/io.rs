//! File output helpers shared by every command: atomic writes (temp file + rename) and `.npy` I/O with
//! shape checks that name the file.

use crate::error::{Error, Result};
use ndarray::ArrayD;
use ndarray_npy::{ReadNpyExt, WriteNpyExt};
use std::io::Write;
use std::path::{Path, PathBuf};

fn temp_path(path: &Path) -> PathBuf {
    let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    path.with_file_name(format!(".{name}.{}.tmp", std::process::id()))
}

/// Write `bytes` to `path` via a temporary file in the same directory and a rename.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    if let Some(dir) = path.parent() {
        if !dir.as_os_str().is_empty() {
            std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
        }
    }
    let tmp = temp_path(path);
    let res = (|| {
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(bytes)?;
        f.sync_data().ok();
        std::fs::rename(&tmp, path)
    })();
    if let Err(e) = res {
        let _ = std::fs::remove_file(&tmp);
        return Err(Error::io(path, e));
    }
    Ok(())
}

/// Serialise an array as `.npy` and write it atomically.
pub fn write_npy<A, S, D>(path: &Path, arr: &ndarray::ArrayBase<S, D>) -> Result<()>
where
    A: ndarray_npy::WritableElement,
    S: ndarray::Data<Elem = A>,
    D: ndarray::Dimension,
{
    let mut buf = Vec::new();
    arr.write_npy(&mut buf).map_err(|e| Error::file(path, format!("cannot encode npy: {e}")))?;
    write_atomic(path, &buf)
}

/// Read an f32 `.npy` of any rank (f64 files are converted).
pub fn read_npy_f32(path: &Path) -> Result<ArrayD<f32>> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    if let Ok(a) = ArrayD::<f32>::read_npy(&bytes[..]) {
        return Ok(a);
    }
    match ArrayD::<f64>::read_npy(&bytes[..]) {
        Ok(a) => Ok(a.mapv(|v| v as f32)),
        Err(e) => Err(Error::file(path, format!("not a float32/float64 npy array: {e}"))),
    }
}

/// Read an f64 `.npy` of any rank (f32 files are converted).
pub fn read_npy_f64(path: &Path) -> Result<ArrayD<f64>> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    if let Ok(a) = ArrayD::<f64>::read_npy(&bytes[..]) {
        return Ok(a);
    }
    match ArrayD::<f32>::read_npy(&bytes[..]) {
        Ok(a) => Ok(a.mapv(|v| v as f64)),
        Err(e) => Err(Error::file(path, format!("not a float32/float64 npy array: {e}"))),
    }
}

/// Read an integer `.npy` (int64 or int32).
pub fn read_npy_i64(path: &Path) -> Result<ArrayD<i64>> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    if let Ok(a) = ArrayD::<i64>::read_npy(&bytes[..]) {
        return Ok(a);
    }
    match ArrayD::<i32>::read_npy(&bytes[..]) {
        Ok(a) => Ok(a.mapv(|v| v as i64)),
        Err(e) => Err(Error::file(path, format!("not an int64/int32 npy array: {e}"))),
    }
}

/// Check an array's shape against an expectation (`None` = any size on that axis).
pub fn check_shape(path: &Path, shape: &[usize], expected: &[Option<usize>], what: &str) -> Result<()> {
    let ok = shape.len() == expected.len() && shape.iter().zip(expected).all(|(s, e)| e.is_none_or(|e| e == *s));
    if ok {
        return Ok(());
    }
    let exp: Vec<String> = expected.iter().map(|e| e.map(|v| v.to_string()).unwrap_or("_".into())).collect();
    Err(Error::file(path, format!("{what}: expected shape ({}), found {:?}", exp.join(", "), shape)))
}

/// Reject NaN / inf with the file's name.
pub fn check_finite(path: &Path, data: &[f32]) -> Result<()> {
    if let Some(i) = data.iter().position(|v| !v.is_finite()) {
        return Err(Error::file(path, format!("non-finite value {} at flat index {i}", data[i])));
    }
    Ok(())
}
