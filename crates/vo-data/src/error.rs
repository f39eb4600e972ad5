//! The one error type of this crate: every variant names the file it is about (and the line,
//! where there is one), so a user can fix the input without reading the code.

use std::path::PathBuf;

/// Result alias used throughout `vo-data`.
pub type Result<T> = std::result::Result<T, DataError>;

/// Everything that can go wrong while reading or preparing data.
#[derive(Debug, thiserror::Error)]
pub enum DataError {
    /// A file or directory could not be opened, listed or read.
    #[error("cannot read {}: {source}", path.display())]
    Io {
        /// The file or directory.
        path: PathBuf,
        /// The underlying error.
        #[source]
        source: std::io::Error,
    },
    /// A file could not be written.
    #[error("cannot write {}: {source}", path.display())]
    Write {
        /// The file.
        path: PathBuf,
        /// The underlying error.
        #[source]
        source: std::io::Error,
    },
    /// A line of a text file is malformed.
    #[error("{}:{line}: {msg}", path.display())]
    Parse {
        /// The file.
        path: PathBuf,
        /// 1-based line number.
        line: usize,
        /// What is wrong.
        msg: String,
    },
    /// A token of a text file is malformed at a known 1-based line and character column.
    #[error("{}:{line}:{column}: {msg}", path.display())]
    ParseAt {
        /// The file.
        path: PathBuf,
        /// 1-based line number.
        line: usize,
        /// 1-based character column.
        column: usize,
        /// What is wrong.
        msg: String,
    },
    /// A 3×4 pose of a trajectory file is not finite or not a proper rotation (the validator and
    /// tolerance vo-metrics' file-mode reader uses).
    #[error("{}:{line}: {source}", path.display())]
    BadPose {
        /// The file.
        path: PathBuf,
        /// 1-based line number.
        line: usize,
        /// What is wrong with the pose.
        #[source]
        source: vo_geometry::GeometryError,
    },
    /// A timestamp is not later than the one before it.
    #[error(
        "{}:{line}: timestamp {time} does not increase (previous {previous}); times must be strictly increasing",
        path.display()
    )]
    TimeNotIncreasing {
        /// The file.
        path: PathBuf,
        /// 1-based line number.
        line: usize,
        /// This line's time in seconds.
        time: f64,
        /// The previous line's time.
        previous: f64,
    },
    /// A calibration value is NaN or infinite.
    #[error("{}:{line}: `{key}` holds a non-finite number", path.display())]
    NonFiniteCalib {
        /// The file.
        path: PathBuf,
        /// 1-based line number.
        line: usize,
        /// The key.
        key: String,
    },
    /// A projection or intrinsics matrix has a zero (or negative) focal length.
    #[error(
        "{}:{line}: `{key}` has {which} = {value}; a camera needs a positive focal length",
        path.display()
    )]
    BadFocal {
        /// The file.
        path: PathBuf,
        /// 1-based line number.
        line: usize,
        /// The key (e.g. `P2`).
        key: String,
        /// `fx` or `fy`.
        which: &'static str,
        /// The value found.
        value: f64,
    },
    /// A calibration file lacks a key.
    #[error("{}: missing key `{key}`", path.display())]
    MissingKey {
        /// The file.
        path: PathBuf,
        /// The key that was expected.
        key: String,
    },
    /// A PNG could not be decoded or encoded.
    #[error("cannot decode image {}: {msg}", path.display())]
    Image {
        /// The file.
        path: PathBuf,
        /// The decoder's message.
        msg: String,
    },
    /// The video decoder cannot be started (issue 20: video goes through ffmpeg on the PATH).
    #[error(
        "cannot run `{program}`: not found; vo decodes video through ffmpeg \
         (install it: `apt-get install ffmpeg` on Debian/Ubuntu, `brew install ffmpeg` on macOS)"
    )]
    FfmpegMissing {
        /// The program that was looked for.
        program: String,
    },
    /// ffmpeg could not decode a video; `msg` ends with the tail of ffmpeg's stderr.
    #[error("cannot decode video {}: {msg}", path.display())]
    VideoDecode {
        /// The video file.
        path: PathBuf,
        /// What went wrong and ffmpeg's last stderr lines.
        msg: String,
    },
    /// A velodyne `.bin` is not a whole number of float32 N×4 records.
    #[error("{}: size {size} bytes is not a multiple of 16 (velodyne scans are float32 N×4)", path.display())]
    VelodyneSize {
        /// The file.
        path: PathBuf,
        /// Its size in bytes.
        size: u64,
    },
    /// A velodyne point holds NaN or inf (KITTI scans never do: the file is corrupt).
    #[error("{}: point {index} has a non-finite value {value} (velodyne scans hold finite float32 x y z reflectance)", path.display())]
    VelodyneNonFinite {
        /// The file.
        path: PathBuf,
        /// The point's index (0-based record number).
        index: usize,
        /// The first non-finite number of the point.
        value: f32,
    },
    /// The ground-truth depth cache could not be written (e.g. a read-only dataset).
    #[error("cannot write the ground-truth depth cache {}: {source} (a read-only dataset? put the cache elsewhere with --cache-dir DIR)", path.display())]
    CacheWrite {
        /// The cache file or its folder.
        path: PathBuf,
        /// The underlying error.
        #[source]
        source: std::io::Error,
    },
    /// A data set is inconsistent (e.g. fewer images than poses) or cannot be used as asked.
    #[error("{}: {msg}", path.display())]
    Invalid {
        /// The file or directory the problem is about.
        path: PathBuf,
        /// What is wrong.
        msg: String,
    },
    /// A configuration or argument is not usable (no file involved).
    #[error("{0}")]
    Config(String),
    /// Building a tensor failed.
    #[error("tensor: {0}")]
    Tensor(#[from] candle_core::Error),
    /// A background loader thread stopped without sending its batch.
    #[error("loader worker {0} stopped unexpectedly")]
    WorkerGone(usize),
}

impl DataError {
    /// Wraps an I/O error with the path it happened on.
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        DataError::Io {
            path: path.into(),
            source,
        }
    }

    /// A parse error at a 1-based line of a file.
    pub fn parse(path: impl Into<PathBuf>, line: usize, msg: impl Into<String>) -> Self {
        DataError::Parse {
            path: path.into(),
            line,
            msg: msg.into(),
        }
    }

    /// An inconsistency in a file or directory.
    pub fn invalid(path: impl Into<PathBuf>, msg: impl Into<String>) -> Self {
        DataError::Invalid {
            path: path.into(),
            msg: msg.into(),
        }
    }
}
