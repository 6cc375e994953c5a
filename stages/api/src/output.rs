//! Outputs written as streams: a stage that produces a large array writes it piece by piece
//! through an [`NpyWriter`] into a file the engine provides (in the store, hashed while written),
//! so the whole array never has to exist in memory.

use crate::npy::{self, Element};
use crate::{Context, FileData, StageError, WrittenFile};
use std::io::{self, BufWriter, Write};
use std::marker::PhantomData;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

/// Where an output file is written. The engine's sink lives in the store and hashes as it
/// writes; [`temp_sink`] (the default of [`Context::create_output`]) is a plain temporary file.
pub trait OutputSink: Write + Send {
    /// Flushes, closes and returns the finished file.
    fn finish(self: Box<Self>) -> io::Result<FileData>;
}

static TEMP_COUNTER: AtomicU64 = AtomicU64::new(0);

/// A fresh file name in `dir` that no other process or call uses (`.tmp-PID-N`, the store's
/// temporary-file convention, so a crash's leftovers are recognisable).
pub fn unique_temp_path(dir: &Path) -> PathBuf {
    let unique = TEMP_COUNTER.fetch_add(1, Ordering::Relaxed);
    dir.join(format!(".tmp-{}-out-{unique}", std::process::id()))
}

struct TempFileSink {
    file: std::fs::File,
    path: PathBuf,
}

impl Write for TempFileSink {
    fn write(&mut self, bytes: &[u8]) -> io::Result<usize> {
        self.file.write(bytes)
    }
    fn flush(&mut self) -> io::Result<()> {
        self.file.flush()
    }
}

impl OutputSink for TempFileSink {
    fn finish(mut self: Box<Self>) -> io::Result<FileData> {
        self.file.flush()?;
        let path = std::mem::take(&mut self.path);
        Ok(FileData::Written(std::sync::Arc::new(WrittenFile::open(path, None)?)))
    }
}

/// An abandoned stream (a failed stage) leaves nothing behind.
impl Drop for TempFileSink {
    fn drop(&mut self) {
        if !self.path.as_os_str().is_empty() {
            let _ = std::fs::remove_file(&self.path);
        }
    }
}

/// A sink writing a new temporary file in `dir` (nothing hashed: the store hashes it on arrival).
pub fn temp_sink(dir: &Path) -> io::Result<Box<dyn OutputSink>> {
    let path = unique_temp_path(dir);
    let file = std::fs::OpenOptions::new().write(true).create_new(true).open(&path)?;
    Ok(Box::new(TempFileSink { file, path }))
}

/// Writes one `.npy` array whose shape is known up front, in C order, in pieces of any size.
/// Finishing checks that exactly the shape's element count was written.
pub struct NpyWriter<T: Element> {
    out: BufWriter<Box<dyn OutputSink>>,
    shape: Vec<usize>,
    remaining: usize,
    staged: Vec<u8>,
    element: PhantomData<T>,
}

fn io_error(e: io::Error) -> StageError {
    StageError::Failed(format!("writing an output array failed: {e}"))
}

impl<T: Element> NpyWriter<T> {
    pub fn create(ctx: &dyn Context, shape: &[usize]) -> Result<NpyWriter<T>, StageError> {
        let sink = ctx.create_output().map_err(io_error)?;
        let mut out = BufWriter::with_capacity(1 << 20, sink);
        out.write_all(&npy::header_bytes::<T>(shape)).map_err(io_error)?;
        Ok(NpyWriter {
            out,
            shape: shape.to_vec(),
            remaining: shape.iter().product(),
            staged: Vec::new(),
            element: PhantomData,
        })
    }

    /// Appends the next elements in C order.
    pub fn write(&mut self, data: &[T]) -> Result<(), StageError> {
        if data.len() > self.remaining {
            return Err(StageError::Failed(format!(
                "an output array of shape {:?} was given {} elements too many (a bug in the stage)",
                self.shape,
                data.len() - self.remaining
            )));
        }
        self.remaining -= data.len();
        if cfg!(target_endian = "little") {
            self.out.write_all(bytemuck::cast_slice(data)).map_err(io_error)
        } else {
            self.staged.clear();
            npy::extend_le(&mut self.staged, data);
            self.out.write_all(&self.staged).map_err(io_error)
        }
    }

    pub fn finish(self) -> Result<FileData, StageError> {
        if self.remaining != 0 {
            return Err(StageError::Failed(format!(
                "an output array of shape {:?} is {} elements short (a bug in the stage)",
                self.shape, self.remaining
            )));
        }
        let sink = self.out.into_inner().map_err(|e| io_error(e.into_error()))?;
        sink.finish().map_err(io_error)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{Artifact, TestContext};

    #[test]
    fn a_streamed_array_reads_back_in_place_and_numpy_s_bytes() {
        let mut writer = NpyWriter::<f32>::create(&TestContext, &[3, 2]).unwrap();
        writer.write(&[1.0, 2.0]).unwrap();
        writer.write(&[3.0, 4.0, 5.0, 6.0]).unwrap();
        let data = writer.finish().unwrap();
        let path = match &data {
            FileData::Written(file) => file.path.clone(),
            other => panic!("not streamed: {other:?}"),
        };
        // The same bytes as the in-memory encoder, viewed without a copy.
        let expected = npy::encode(&npy::Array::new(vec![3, 2], vec![1.0f32, 2.0, 3.0, 4.0, 5.0, 6.0]));
        assert_eq!(data.as_bytes(), &expected[..]);
        let artifact = Artifact::new("t").with_data("a.npy", data);
        let view = artifact.array::<f32>("a.npy").unwrap();
        assert_eq!(view.shape, vec![3, 2]);
        assert_eq!(view.rows(1..2), &[3.0, 4.0]);
        view.release_rows(0..3);
        assert_eq!(view.data(), &[1.0, 2.0, 3.0, 4.0, 5.0, 6.0], "released pages read back the same");
        assert!(matches!(artifact.array::<u8>("a.npy"), Err(crate::ArtifactError::BadFile { .. })));
        drop(view);
        drop(artifact);
        assert!(!path.exists(), "a stream nobody stored is removed");
    }

    #[test]
    fn a_wrong_element_count_is_an_error() {
        let mut writer = NpyWriter::<u8>::create(&TestContext, &[4]).unwrap();
        assert!(writer.write(&[1, 2, 3, 4, 5]).is_err(), "too many");
        writer.write(&[1, 2]).unwrap();
        let message = writer.finish().unwrap_err().to_string();
        assert!(message.contains("2 elements short"), "{message}");
    }

    #[test]
    fn an_array_shaped_check_names_the_shape() {
        let artifact = Artifact::new("t").with_npy("a.npy", &npy::Array::new(vec![2, 3], vec![0u16; 6]));
        assert!(artifact.array_shaped::<u16>("a.npy", &[Some(2), None]).is_ok());
        let message = artifact.array_shaped::<u16>("a.npy", &[Some(3), None]).err().unwrap().to_string();
        assert!(message.contains("[2, 3]") && message.contains("(3, any)"), "{message}");
    }
}
