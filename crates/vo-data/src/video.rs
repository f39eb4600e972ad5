//! Video input (issue 20, docs/protocols.md §6): frames decoded by `ffmpeg` on the PATH and
//! streamed as raw `rgb24` over a pipe (no temporary image dump), each with its presentation time
//! in seconds on the file's own timeline.
//!
//! ffmpeg's `showinfo` filter reports every decoded frame's `pts_time` and size on stderr, one
//! line per frame and in the order the frames leave on stdout, so one pass gives both the pixels
//! and the times. `--start` seeks on the input with `-copyts` (times stay those of the file);
//! the start, duration and stride are then applied here by frame time, so the selection does not
//! depend on where ffmpeg's seek landed.

use std::io::{BufRead, BufReader, Read};
use std::path::{Path, PathBuf};
use std::process::{Child, ChildStdout, Command, Stdio};
use std::sync::mpsc::{channel, Receiver};
use std::thread::JoinHandle;

use crate::error::{DataError, Result};
use crate::image_io::RgbImage;

/// Lines of ffmpeg's stderr kept for an error message.
const STDERR_TAIL: usize = 8;

/// Which frames of a video are read.
#[derive(Debug, Clone, PartialEq)]
pub struct VideoOptions {
    /// Keep every `stride`-th frame of the selected time range (1 = every frame).
    pub stride: usize,
    /// Seconds into the video of the first frame kept.
    pub start: f64,
    /// Seconds of video kept from `start` (None = to the end).
    pub duration: Option<f64>,
    /// The ffmpeg program (a name looked up on the PATH, or a path).
    pub ffmpeg: PathBuf,
}

impl Default for VideoOptions {
    /// Every frame from the start to the end, `ffmpeg` from the PATH.
    fn default() -> Self {
        VideoOptions {
            stride: 1,
            start: 0.0,
            duration: None,
            ffmpeg: PathBuf::from("ffmpeg"),
        }
    }
}

impl VideoOptions {
    /// Rejects a zero stride and negative or non-finite times.
    pub fn validate(&self) -> Result<()> {
        if self.stride == 0 {
            return Err(DataError::Config("--stride must be at least 1".into()));
        }
        if !(self.start.is_finite() && self.start >= 0.0) {
            return Err(DataError::Config(format!(
                "--start must be a time ≥ 0 seconds, got {}",
                self.start
            )));
        }
        if let Some(d) = self.duration {
            if !(d.is_finite() && d > 0.0) {
                return Err(DataError::Config(format!(
                    "--duration must be a time > 0 seconds, got {d}"
                )));
            }
        }
        Ok(())
    }
}

/// One decoded frame.
#[derive(Debug, Clone, PartialEq)]
pub struct VideoFrame {
    /// Position of the frame among all frames ffmpeg decoded (0 = the first one after the seek).
    pub decoded_index: usize,
    /// Presentation time in seconds on the video's timeline.
    pub time: f64,
    /// The pixels.
    pub image: RgbImage,
}

/// What `showinfo` says about one frame.
#[derive(Debug, Clone, Copy, PartialEq)]
struct FrameInfo {
    time: f64,
    width: usize,
    height: usize,
}

/// Parses a `showinfo` frame line (`... n: 3 pts: 1536 pts_time:0.3 ... s:64x48 ...`); None for
/// any other stderr line.
fn parse_showinfo(line: &str) -> Option<std::result::Result<FrameInfo, String>> {
    if !line.contains("Parsed_showinfo") {
        return None;
    }
    let time = line
        .split_whitespace()
        .find_map(|t| t.strip_prefix("pts_time:"))?;
    let size = line.split_whitespace().find_map(|t| t.strip_prefix("s:"));
    let parsed = (|| -> std::result::Result<FrameInfo, String> {
        let time: f64 = time
            .parse()
            .ok()
            .filter(|t: &f64| t.is_finite())
            .ok_or_else(|| format!("frame without a usable time (pts_time:{time})"))?;
        let (w, h) = size
            .and_then(|s| s.split_once('x'))
            .and_then(|(w, h)| Some((w.parse().ok()?, h.parse().ok()?)))
            .filter(|&(w, h): &(usize, usize)| w > 0 && h > 0)
            .ok_or_else(|| "frame without a size".to_string())?;
        Ok(FrameInfo {
            time,
            width: w,
            height: h,
        })
    })();
    Some(parsed)
}

/// The frames of a video file, decoded by ffmpeg as they are read.
pub struct VideoReader {
    path: PathBuf,
    opts: VideoOptions,
    child: Child,
    stdout: ChildStdout,
    /// Each frame's `showinfo` line, parsed on the stderr thread.
    frames: Receiver<std::result::Result<FrameInfo, String>>,
    stderr_thread: Option<JoinHandle<Vec<String>>>,
    /// The first frame's size; every frame is decoded at it.
    size: Option<(usize, usize)>,
    decoded: usize,
    kept_in_range: usize,
    finished: bool,
}

impl std::fmt::Debug for VideoReader {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("VideoReader")
            .field("path", &self.path)
            .field("opts", &self.opts)
            .field("decoded", &self.decoded)
            .finish()
    }
}

/// The error for a program that cannot be started.
fn spawn_error(program: &Path, e: std::io::Error) -> DataError {
    if e.kind() == std::io::ErrorKind::NotFound {
        DataError::FfmpegMissing {
            program: program.display().to_string(),
        }
    } else {
        DataError::io(program, e)
    }
}

impl VideoReader {
    /// Starts ffmpeg on `path`; frames come from iterating.
    pub fn open(path: &Path, opts: &VideoOptions) -> Result<Self> {
        opts.validate()?;
        if !path.is_file() {
            return Err(DataError::io(
                path,
                std::io::Error::new(std::io::ErrorKind::NotFound, "no such video file"),
            ));
        }
        let mut cmd = Command::new(&opts.ffmpeg);
        cmd.args(["-hide_banner", "-nostdin", "-nostats", "-loglevel", "info"]);
        if opts.start > 0.0 {
            cmd.args(["-copyts", "-ss", &format!("{}", opts.start)]);
        }
        cmd.arg("-i").arg(path);
        cmd.args([
            "-map",
            "0:v:0",
            "-vf",
            "showinfo",
            "-fps_mode",
            "passthrough",
            "-f",
            "rawvideo",
            "-pix_fmt",
            "rgb24",
            "pipe:1",
        ]);
        cmd.stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped());
        let mut child = cmd.spawn().map_err(|e| spawn_error(&opts.ffmpeg, e))?;
        let stdout = child.stdout.take().expect("stdout is piped");
        let stderr = child.stderr.take().expect("stderr is piped");
        let (tx, rx) = channel();
        // ffmpeg blocks when a pipe fills: stderr is drained on its own thread while the frames
        // are read from stdout here.
        let stderr_thread = std::thread::spawn(move || {
            let mut tail = Vec::new();
            for line in BufReader::new(stderr).lines() {
                let Ok(line) = line else { break };
                match parse_showinfo(&line) {
                    Some(info) => {
                        let _ = tx.send(info);
                    }
                    None if line.contains("Parsed_showinfo") => {}
                    None => {
                        tail.push(line);
                        if tail.len() > STDERR_TAIL {
                            tail.remove(0);
                        }
                    }
                }
            }
            tail
        });
        Ok(VideoReader {
            path: path.to_path_buf(),
            opts: opts.clone(),
            child,
            stdout,
            frames: rx,
            stderr_thread: Some(stderr_thread),
            size: None,
            decoded: 0,
            kept_in_range: 0,
            finished: false,
        })
    }

    /// The video file.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Stops ffmpeg (when the selection ended early) and collects its stderr tail.
    fn finish(&mut self, kill: bool) -> (Option<std::process::ExitStatus>, Vec<String>) {
        self.finished = true;
        if kill {
            let _ = self.child.kill();
        }
        let status = self.child.wait().ok();
        let tail = self
            .stderr_thread
            .take()
            .and_then(|t| t.join().ok())
            .unwrap_or_default();
        (status, tail)
    }

    /// The decode error for this file: what went wrong and ffmpeg's last stderr lines.
    fn decode_error(&mut self, what: String) -> DataError {
        let (status, tail) = self.finish(true);
        let status = status.map(|s| s.to_string()).unwrap_or_default();
        DataError::VideoDecode {
            path: self.path.clone(),
            msg: format!("{what} (ffmpeg {status}): {}", tail.join(" | ")),
        }
    }

    /// The next frame ffmpeg decodes, None at the end of the stream.
    fn next_decoded(&mut self) -> Result<Option<(FrameInfo, Vec<u8>)>> {
        let info = match self.frames.recv() {
            Ok(Ok(info)) => info,
            Ok(Err(why)) => return Err(self.decode_error(why)),
            Err(_) => {
                // stderr closed: ffmpeg is done. A non-zero exit is a decode failure.
                let (status, tail) = self.finish(false);
                return match status {
                    Some(s) if s.success() && self.decoded > 0 => Ok(None),
                    Some(s) if s.success() => Err(DataError::VideoDecode {
                        path: self.path.clone(),
                        msg: format!("ffmpeg decoded no video frame: {}", tail.join(" | ")),
                    }),
                    s => Err(DataError::VideoDecode {
                        path: self.path.clone(),
                        msg: format!(
                            "ffmpeg failed ({}): {}",
                            s.map(|s| s.to_string()).unwrap_or_default(),
                            tail.join(" | ")
                        ),
                    }),
                };
            }
        };
        let (w, h) = *self.size.get_or_insert((info.width, info.height));
        let mut bytes = vec![0u8; 3 * w * h];
        if let Err(e) = self.stdout.read_exact(&mut bytes) {
            let what = format!("frame {} ends early ({e})", self.decoded);
            return Err(self.decode_error(what));
        }
        self.decoded += 1;
        Ok(Some((info, bytes)))
    }

    /// The next frame of the selection (start, duration, stride), None after the last one.
    fn next_selected(&mut self) -> Result<Option<VideoFrame>> {
        let end = self.opts.duration.map(|d| self.opts.start + d);
        loop {
            let Some((info, bytes)) = self.next_decoded()? else {
                return Ok(None);
            };
            // Half a microsecond of slack: ffmpeg prints times rounded to its time base.
            if info.time + 5e-7 < self.opts.start {
                continue;
            }
            if end.is_some_and(|e| info.time >= e - 5e-7) {
                self.finish(true);
                return Ok(None);
            }
            let k = self.kept_in_range;
            self.kept_in_range += 1;
            if !k.is_multiple_of(self.opts.stride) {
                continue;
            }
            let Some(image) = self
                .size
                .and_then(|(w, h)| RgbImage::from_rgb24(w, h, &bytes))
            else {
                return Err(self.decode_error("a frame's bytes do not match its size".into()));
            };
            return Ok(Some(VideoFrame {
                decoded_index: self.decoded - 1,
                time: info.time,
                image,
            }));
        }
    }
}

impl Iterator for VideoReader {
    type Item = Result<VideoFrame>;

    fn next(&mut self) -> Option<Self::Item> {
        if self.finished {
            return None;
        }
        match self.next_selected() {
            Ok(Some(f)) => Some(Ok(f)),
            Ok(None) => None,
            Err(e) => {
                self.finished = true;
                Some(Err(e))
            }
        }
    }
}

impl Drop for VideoReader {
    fn drop(&mut self) {
        if !self.finished {
            self.finish(true);
        }
    }
}

/// A video's selected frames at the network's input size and their times.
#[derive(Debug, Clone, PartialEq)]
pub struct DecodedVideo {
    /// The frames, resized to the requested size.
    pub frames: Vec<RgbImage>,
    /// Each frame's presentation time in seconds.
    pub times: Vec<f64>,
    /// The video's own (width, height).
    pub frame_size: (usize, usize),
}

/// Reads the selected frames of `path`, each resized to `height`×`width` as it arrives (a long
/// video's full-size frames would not fit in memory; the networks take the resized ones anyway),
/// with a frame counter on stderr when `progress`.
pub fn decode_resized(
    path: &Path,
    opts: &VideoOptions,
    (height, width): (usize, usize),
    progress: bool,
) -> Result<DecodedVideo> {
    let pb = if progress {
        let pb = indicatif::ProgressBar::new_spinner();
        pb.set_style(
            indicatif::ProgressStyle::with_template("{spinner} {pos} frames decoded  {per_sec}")
                .unwrap_or_else(|_| indicatif::ProgressStyle::default_spinner()),
        );
        pb
    } else {
        indicatif::ProgressBar::hidden()
    };
    let mut out = DecodedVideo {
        frames: Vec::new(),
        times: Vec::new(),
        frame_size: (0, 0),
    };
    for frame in VideoReader::open(path, opts)? {
        let frame = frame?;
        out.frame_size = (frame.image.width, frame.image.height);
        out.frames.push(frame.image.resized(height, width));
        out.times.push(frame.time);
        pb.inc(1);
    }
    pb.finish_and_clear();
    if out.frames.is_empty() {
        return Err(DataError::VideoDecode {
            path: path.to_path_buf(),
            msg: format!(
                "no frame in the selected range (from {} s{})",
                opts.start,
                opts.duration
                    .map(|d| format!(" for {d} s"))
                    .unwrap_or_default()
            ),
        });
    }
    Ok(out)
}

/// Whether `program` (e.g. `ffmpeg`) can be started.
pub fn program_available(program: &str) -> bool {
    Command::new(program)
        .arg("-version")
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .is_ok_and(|s| s.success())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Whether ffmpeg is on the PATH; without it, fails under `VO_REQUIRE_FFMPEG` and otherwise
    /// prints why the test is skipped.
    fn have_ffmpeg() -> bool {
        if program_available("ffmpeg") {
            return true;
        }
        assert!(
            std::env::var_os("VO_REQUIRE_FFMPEG").is_none(),
            "VO_REQUIRE_FFMPEG is set but ffmpeg is not on PATH"
        );
        println!("skipped: ffmpeg not on PATH (apt-get install ffmpeg)");
        false
    }

    /// Makes a `seconds`-long 32×24 test clip at `fps`, or None when ffmpeg is absent.
    fn clip(dir: &Path, seconds: f64, fps: u32) -> Option<PathBuf> {
        if !have_ffmpeg() {
            return None;
        }
        let p = dir.join("clip.mp4");
        let ok = Command::new("ffmpeg")
            .args([
                "-hide_banner",
                "-loglevel",
                "error",
                "-y",
                "-f",
                "lavfi",
                "-i",
            ])
            .arg(format!("testsrc=size=32x24:rate={fps}"))
            .args(["-t", &seconds.to_string(), "-pix_fmt", "yuv420p"])
            .arg(&p)
            .status()
            .unwrap();
        assert!(ok.success());
        Some(p)
    }

    fn read_all(p: &Path, opts: &VideoOptions) -> Vec<VideoFrame> {
        VideoReader::open(p, opts)
            .unwrap()
            .collect::<Result<Vec<_>>>()
            .unwrap()
    }

    #[test]
    fn showinfo_lines_give_time_and_size() {
        let line = "[Parsed_showinfo_0 @ 0x5] n:   3 pts:   1536 pts_time:0.3     pos: 48 \
                    fmt:yuv420p sar:1/1 s:64x48 i:P iskey:1";
        let info = parse_showinfo(line).unwrap().unwrap();
        assert_eq!((info.time, info.width, info.height), (0.3, 64, 48));
        assert!(parse_showinfo("[Parsed_showinfo_0 @ 0x5] config in time_base: 1/10").is_none());
        assert!(parse_showinfo("frame=  10 fps=0.0").is_none());
        let bad = "[Parsed_showinfo_0 @ 0x5] n: 0 pts: NOPTS pts_time:NOPTS s:4x4";
        assert!(parse_showinfo(bad).unwrap().is_err());
    }

    #[test]
    fn reads_every_frame_with_its_time() {
        let dir = tempfile::tempdir().unwrap();
        let Some(p) = clip(dir.path(), 1.0, 10) else {
            return;
        };
        let frames = read_all(&p, &VideoOptions::default());
        assert_eq!(frames.len(), 10);
        for (i, f) in frames.iter().enumerate() {
            assert!((f.time - i as f64 * 0.1).abs() < 1e-6, "{i}: {}", f.time);
            assert_eq!((f.image.width, f.image.height), (32, 24));
        }
        // testsrc is not flat: the pixels arrived.
        let img = &frames[0].image;
        assert!(img.data.iter().any(|&v| v > 0.5) && img.data.iter().any(|&v| v < 0.2));
    }

    #[test]
    fn stride_start_and_duration_select_by_time() {
        let dir = tempfile::tempdir().unwrap();
        let Some(p) = clip(dir.path(), 2.0, 10) else {
            return;
        };
        let opts = VideoOptions {
            stride: 3,
            start: 0.5,
            duration: Some(1.0),
            ..VideoOptions::default()
        };
        // Frames 0.5 … 1.4 s, every third: 0.5, 0.8, 1.1, 1.4.
        let times: Vec<f64> = read_all(&p, &opts).iter().map(|f| f.time).collect();
        let want = [0.5, 0.8, 1.1, 1.4];
        assert_eq!(times.len(), want.len(), "{times:?}");
        for (t, w) in times.iter().zip(want) {
            assert!((t - w).abs() < 1e-6, "{times:?}");
        }
        let stride2 = VideoOptions {
            stride: 2,
            ..VideoOptions::default()
        };
        assert_eq!(read_all(&p, &stride2).len(), 10);
    }

    #[test]
    fn decoded_frames_are_resized_and_an_empty_range_is_an_error() {
        let dir = tempfile::tempdir().unwrap();
        let Some(p) = clip(dir.path(), 0.5, 10) else {
            return;
        };
        let v = decode_resized(&p, &VideoOptions::default(), (8, 16), false).unwrap();
        assert_eq!(v.frame_size, (32, 24));
        assert_eq!((v.frames.len(), v.times.len()), (5, 5));
        assert!(v.frames.iter().all(|f| (f.width, f.height) == (16, 8)));
        let late = VideoOptions {
            start: 30.0,
            ..VideoOptions::default()
        };
        let msg = decode_resized(&p, &late, (8, 16), false)
            .unwrap_err()
            .to_string();
        assert!(msg.contains("clip.mp4"), "{msg}");
    }

    #[test]
    fn bad_options_missing_ffmpeg_and_broken_files_are_clear_errors() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("not_a_video.mp4");
        std::fs::write(&p, b"this is not a video").unwrap();
        for (opts, want) in [
            (
                VideoOptions {
                    stride: 0,
                    ..VideoOptions::default()
                },
                "--stride",
            ),
            (
                VideoOptions {
                    start: -1.0,
                    ..VideoOptions::default()
                },
                "--start",
            ),
            (
                VideoOptions {
                    duration: Some(0.0),
                    ..VideoOptions::default()
                },
                "--duration",
            ),
        ] {
            let msg = VideoReader::open(&p, &opts).unwrap_err().to_string();
            assert!(msg.contains(want), "{msg}");
        }
        let gone = VideoOptions {
            ffmpeg: dir.path().join("no-ffmpeg-here"),
            ..VideoOptions::default()
        };
        let e = VideoReader::open(&p, &gone).unwrap_err();
        assert!(matches!(e, DataError::FfmpegMissing { .. }), "{e:?}");
        assert!(e.to_string().contains("apt-get install ffmpeg"), "{e}");
        let msg = VideoReader::open(&dir.path().join("none.mp4"), &VideoOptions::default())
            .unwrap_err()
            .to_string();
        assert!(
            msg.contains("none.mp4") && msg.contains("no such video"),
            "{msg}"
        );
        if !have_ffmpeg() {
            return;
        }
        let e = VideoReader::open(&p, &VideoOptions::default())
            .unwrap()
            .next()
            .unwrap()
            .unwrap_err();
        let msg = e.to_string();
        assert!(matches!(e, DataError::VideoDecode { .. }), "{e:?}");
        assert!(
            msg.contains("not_a_video.mp4") && msg.contains("Invalid data"),
            "{msg}"
        );
    }
}
