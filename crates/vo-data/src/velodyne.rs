//! Velodyne scans and the published ground-truth depth protocol of the Eigen split
//! (docs/protocols.md §7), with an on-disk cache so a split's GT maps are computed once.
//! Implements the ground truth of eq. (16) of docs/protocols.md.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use rayon::prelude::*;

use crate::calib::RawCalib;
use crate::error::{DataError, Result};
use crate::image_io::{image_size, DepthMap};
use crate::splits::TestFrame;

/// Reads a velodyne `.bin`: little-endian float32 records (x forward, y left, z up, reflectance).
pub fn read_velodyne(path: &Path) -> Result<Vec<[f32; 4]>> {
    let bytes = std::fs::read(path).map_err(|e| DataError::io(path, e))?;
    parse_velodyne(&bytes, path)
}

/// Parses the bytes of a velodyne `.bin`; `path` only names the source in errors.
pub fn parse_velodyne(bytes: &[u8], path: &Path) -> Result<Vec<[f32; 4]>> {
    if !bytes.len().is_multiple_of(16) {
        return Err(DataError::VelodyneSize {
            path: path.to_path_buf(),
            size: bytes.len() as u64,
        });
    }
    bytes
        .chunks_exact(16)
        .enumerate()
        .map(|(index, r)| {
            let f =
                |i: usize| f32::from_le_bytes([r[4 * i], r[4 * i + 1], r[4 * i + 2], r[4 * i + 3]]);
            let point = [f(0), f(1), f(2), f(3)];
            // Dropping such a point silently would hide a corrupt scan (issue 21).
            match point.iter().find(|v| !v.is_finite()) {
                Some(&value) => Err(DataError::VelodyneNonFinite {
                    path: path.to_path_buf(),
                    index,
                    value,
                }),
                None => Ok(point),
            }
        })
        .collect()
}

/// Writes points as a velodyne `.bin` (for fixtures and tools).
pub fn write_velodyne(path: &Path, points: &[[f32; 4]]) -> Result<()> {
    let bytes: Vec<u8> = points
        .iter()
        .flat_map(|p| p.iter().flat_map(|v| v.to_le_bytes()))
        .collect();
    vo_geometry::io::write_atomic(path, &bytes).map_err(write_err)
}

/// The crate's error for a failed atomic write (the message names the path once).
fn write_err(e: vo_geometry::io::AtomicWriteError) -> DataError {
    DataError::Write {
        path: e.path,
        source: e.source,
    }
}

/// Projects a scan into camera `cam`'s rectified image, exactly as the published Eigen protocol:
/// `P = P_rect_0cam · R_rect_00 · [R|T]`, points with velodyne x ≥ 0, depth = velodyne x,
/// pixel = round(u) − 1, round(v) − 1 (ties to even, as numpy), inside the image, smallest depth
/// wins.
pub fn depth_from_velodyne(
    points: &[[f32; 4]],
    calib: &RawCalib,
    cam: usize,
    height: usize,
    width: usize,
) -> Result<DepthMap> {
    let p = calib
        .velo_to_image(cam)
        .ok_or_else(|| DataError::Config(format!("camera index {cam} is not 0..=3")))?;
    let mut depth = DepthMap::zeros(height, width);
    for pt in points {
        if pt[0] < 0.0 {
            continue;
        }
        // The reference sets reflectance to 1 (homogeneous coordinate) and works in float64.
        let x = [pt[0] as f64, pt[1] as f64, pt[2] as f64, 1.0];
        let row = |i: usize| (0..4).map(|j| p[4 * i + j] * x[j]).sum::<f64>();
        let (a, b, c) = (row(0), row(1), row(2));
        let u = (a / c).round_ties_even() - 1.0;
        let v = (b / c).round_ties_even() - 1.0;
        // NaN/inf (c = 0) fail these comparisons and are dropped, as in the reference.
        if !(u >= 0.0 && v >= 0.0 && u < width as f64 && v < height as f64) {
            continue;
        }
        let idx = v as usize * width + u as usize;
        let d = pt[0];
        let cur = &mut depth.data[idx];
        if *cur == 0.0 || d < *cur {
            *cur = d;
        }
    }
    Ok(depth)
}

/// GT depth maps of a test list, in list order.
#[derive(Debug, Clone, PartialEq)]
pub struct GtDepths {
    /// One map per test frame, at that frame's image size.
    pub maps: Vec<DepthMap>,
    /// True when the maps were read from the cache instead of computed.
    pub from_cache: bool,
    /// The cache file that was read or written.
    pub cache_file: PathBuf,
}

/// Version 2 stores a stamp of every input after the count (version 1 caches are recomputed).
const CACHE_MAGIC: &[u8; 8] = b"VOGTD002";
/// Bumped whenever the projection protocol changes, so stale caches are not reused.
const PROTOCOL_TAG: &str = "eigen-velodyne-x-round-minus-1-min-v1";

fn fnv1a(bytes: &[u8], mut h: u64) -> u64 {
    for &b in bytes {
        h ^= b as u64;
        h = h.wrapping_mul(0x100000001b3);
    }
    h
}

/// The cache file for a list of frames: `<cache_dir>/gt_depth_<hash>.bin`.
pub fn gt_cache_path(cache_dir: &Path, frames: &[TestFrame]) -> PathBuf {
    let mut h = fnv1a(PROTOCOL_TAG.as_bytes(), 0xcbf29ce484222325);
    for f in frames {
        h = fnv1a(f.velodyne_path().to_string_lossy().as_bytes(), h);
        h = fnv1a(&[f.camera as u8, b'\n'], h);
    }
    cache_dir.join(format!("gt_depth_{h:016x}.bin"))
}

/// Every file a list's GT depth is computed from: each date's two calibration files, then each
/// frame's scan and image (whose size sets the map's size).
fn cache_inputs(raw_root: &Path, frames: &[TestFrame]) -> Vec<PathBuf> {
    let mut dates: Vec<&str> = frames.iter().map(|f| f.date.as_str()).collect();
    dates.sort_unstable();
    dates.dedup();
    let mut files: Vec<PathBuf> = dates
        .iter()
        .flat_map(|d| {
            let dir = raw_root.join(d);
            [
                dir.join("calib_cam_to_cam.txt"),
                dir.join("calib_velo_to_cam.txt"),
            ]
        })
        .collect();
    for f in frames {
        files.push(raw_root.join(f.velodyne_path()));
        files.push(raw_root.join(f.image_path()));
    }
    files
}

/// Stamp used when a file is absent.
const MISSING: u64 = 0;

/// A file's size and modification time folded into one number (`MISSING` when absent): a
/// rewritten scan or calibration changes it, so its cached GT depth is not reused.
fn file_stamp(path: &Path) -> u64 {
    let Ok(meta) = std::fs::metadata(path) else {
        return MISSING;
    };
    let mtime_ns = meta
        .modified()
        .ok()
        .and_then(|t| t.duration_since(std::time::UNIX_EPOCH).ok())
        .map_or(0, |d| d.as_nanos() as u64);
    let h = fnv1a(&meta.len().to_le_bytes(), 0xcbf29ce484222325);
    // Never collide with MISSING.
    fnv1a(&mtime_ns.to_le_bytes(), h).max(1)
}

/// True when no input that exists now differs from when the cache was written. An input that
/// has since been removed does not invalidate it: the cache is then all that is left of it.
fn stamps_match(stored: &[u64], now: &[u64]) -> bool {
    stored.len() == now.len()
        && stored
            .iter()
            .zip(now)
            .all(|(&s, &n)| n == MISSING || s == n)
}

fn read_cache(path: &Path, n: usize, stamps: &[u64]) -> Option<Vec<DepthMap>> {
    let bytes = std::fs::read(path).ok()?;
    if bytes.len() < 24 || &bytes[..8] != CACHE_MAGIC {
        return None;
    }
    let count = u64::from_le_bytes(bytes[8..16].try_into().ok()?) as usize;
    if count != n {
        return None;
    }
    let n_stamps = u64::from_le_bytes(bytes[16..24].try_into().ok()?) as usize;
    let stamp_bytes = bytes.get(24..24 + n_stamps.checked_mul(8)?)?;
    let stored: Vec<u64> = stamp_bytes
        .chunks_exact(8)
        .map(|c| u64::from_le_bytes([c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]]))
        .collect();
    if !stamps_match(&stored, stamps) {
        return None;
    }
    let mut pos = 24 + 8 * n_stamps;
    let mut maps = Vec::with_capacity(n);
    for _ in 0..n {
        let hdr = bytes.get(pos..pos + 8)?;
        let h = u32::from_le_bytes(hdr[..4].try_into().ok()?) as usize;
        let w = u32::from_le_bytes(hdr[4..].try_into().ok()?) as usize;
        pos += 8;
        let body = bytes.get(pos..pos + 4 * h * w)?;
        pos += 4 * h * w;
        let data = body
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect();
        maps.push(DepthMap {
            width: w,
            height: h,
            data,
        });
    }
    (pos == bytes.len()).then_some(maps)
}

fn write_cache(path: &Path, maps: &[DepthMap], stamps: &[u64]) -> Result<()> {
    let werr = |p: &Path, e: std::io::Error| DataError::CacheWrite {
        path: p.to_path_buf(),
        source: e,
    };
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).map_err(|e| werr(dir, e))?;
    }
    let mut out = Vec::new();
    out.extend_from_slice(CACHE_MAGIC);
    out.extend_from_slice(&(maps.len() as u64).to_le_bytes());
    out.extend_from_slice(&(stamps.len() as u64).to_le_bytes());
    for s in stamps {
        out.extend_from_slice(&s.to_le_bytes());
    }
    for m in maps {
        out.extend_from_slice(&(m.height as u32).to_le_bytes());
        out.extend_from_slice(&(m.width as u32).to_le_bytes());
        for v in &m.data {
            out.extend_from_slice(&v.to_le_bytes());
        }
    }
    // Atomic so that a reader never sees a half-written cache.
    vo_geometry::io::write_atomic(path, &out).map_err(|e| werr(&e.path, e.source))
}

/// GT depth for every frame of a test list under `raw_root`, cached in `cache_dir`
/// (default `<raw_root>/.vo-cache`). The map size is the test image's size (read from its
/// header), or `S_rect` of the camera when the image is absent. A missing or unreadable
/// cache is recomputed and rewritten.
pub fn gt_depths(
    raw_root: &Path,
    frames: &[TestFrame],
    cache_dir: Option<&Path>,
) -> Result<GtDepths> {
    let cache_dir = cache_dir
        .map(Path::to_path_buf)
        .unwrap_or_else(|| raw_root.join(".vo-cache"));
    let cache_file = gt_cache_path(&cache_dir, frames);
    let stamps: Vec<u64> = cache_inputs(raw_root, frames)
        .iter()
        .map(|p| file_stamp(p))
        .collect();
    if let Some(maps) = read_cache(&cache_file, frames.len(), &stamps) {
        return Ok(GtDepths {
            maps,
            from_cache: true,
            cache_file,
        });
    }
    let mut calibs: HashMap<String, RawCalib> = HashMap::new();
    for f in frames {
        if !calibs.contains_key(&f.date) {
            calibs.insert(f.date.clone(), RawCalib::read(&raw_root.join(&f.date))?);
        }
    }
    let maps = frames
        .par_iter()
        .map(|f| {
            let calib = &calibs[&f.date];
            let img = raw_root.join(f.image_path());
            let (w, h) = if img.exists() {
                image_size(&img)?
            } else {
                let cam = calib.cam_to_cam.cams.get(f.camera).ok_or_else(|| {
                    DataError::Config(format!("camera index {} is not 0..=3", f.camera))
                })?;
                (cam.s_rect[0] as usize, cam.s_rect[1] as usize)
            };
            let pts = read_velodyne(&raw_root.join(f.velodyne_path()))?;
            depth_from_velodyne(&pts, calib, f.camera, h, w)
        })
        .collect::<Result<Vec<_>>>()?;
    write_cache(&cache_file, &maps, &stamps)?;
    Ok(GtDepths {
        maps,
        from_cache: false,
        cache_file,
    })
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::calib::{CamToCam, CameraCalib, VeloToCam};

    /// A calibration whose velodyne → image map is the KITTI axis swap with f = 10, c = (5, 4):
    /// camera (x, y, z) = (−y_v, −z_v, x_v).
    pub(crate) fn simple_calib() -> RawCalib {
        let ident9 = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0];
        let cam = CameraCalib {
            s: [12.0, 8.0],
            k: ident9,
            d: [0.0; 5],
            r: ident9,
            t: [0.0; 3],
            s_rect: [12.0, 8.0],
            r_rect: ident9,
            p_rect: [10.0, 0.0, 5.0, 0.0, 0.0, 10.0, 4.0, 0.0, 0.0, 0.0, 1.0, 0.0],
        };
        RawCalib {
            cam_to_cam: CamToCam {
                calib_time: "now".into(),
                corner_dist: 0.1,
                cams: [cam; 4],
            },
            velo_to_cam: VeloToCam {
                r: [0.0, -1.0, 0.0, 0.0, 0.0, -1.0, 1.0, 0.0, 0.0],
                t: [0.0; 3],
            },
        }
    }

    #[test]
    fn projection_round_minus_one_and_smallest_wins() {
        let calib = simple_calib();
        // u = 10·(−y)/x + 5, v = 10·(−z)/x + 4.
        let pts = [
            [10.0, 0.0, 0.0, 0.3],   // u = 5, v = 4 → pixel (4, 3), depth 10
            [5.0, 0.0, 0.0, 0.3],    // same pixel, closer: wins
            [20.0, 0.0, 0.0, 0.3],   // same pixel, farther: loses
            [10.0, -2.0, -1.0, 0.0], // u = 7, v = 5 → (6, 4)
            [10.0, -0.46, 0.0, 0.0], // u = 5.46 → round 5 → column 4
            [10.0, -0.56, 0.0, 0.0], // u = 5.56 → round 6 → column 5
            [10.0, -0.25, 0.0, 0.0], // u = 5.25: column 4, loses to depth 5
            [-10.0, 0.0, 0.0, 0.0],  // behind: dropped
            [10.0, 5.0, 0.0, 0.0],   // u = 0 → column −1: outside
            [10.0, -7.0, 0.0, 0.0],  // u = 12 → column 11: inside (width 12)
            [9.0, -6.75, 0.0, 0.0],  // u = 12.5 → ties to even 12 → column 11, depth 9 wins
            [1.0, -1.0, 0.0, 0.0],   // u = 15 → column 14: outside
            [0.0, 0.0, 0.0, 0.0],    // x = 0 kept, divides by zero: dropped
        ];
        let d = depth_from_velodyne(&pts, &calib, 2, 8, 12).unwrap();
        assert_eq!((d.height, d.width), (8, 12));
        assert_eq!(d.get(3, 4), 5.0);
        assert_eq!(d.get(4, 6), 10.0);
        assert_eq!(d.get(3, 5), 10.0);
        assert_eq!(d.get(3, 11), 9.0);
        let nonzero = d.data.iter().filter(|&&v| v > 0.0).count();
        assert_eq!(nonzero, 4);
        // Depth is velodyne x, not camera z: tilt the rectified frame about x (cos 0.8, sin 0.6).
        let mut tilted = calib.clone();
        tilted.cam_to_cam.cams[0].r_rect = [1.0, 0.0, 0.0, 0.0, 0.8, -0.6, 0.0, 0.6, 0.8];
        // Velodyne (10, 0, −7.5) → cam (0, 7.5, 10) → rect (0, 0, 12.5): u = 5, v = 4, camera z
        // 12.5.
        let d4 = depth_from_velodyne(&[[10.0, 0.0, -7.5, 1.0]], &tilted, 2, 8, 12).unwrap();
        assert_eq!(d4.get(3, 4), 10.0);
        let msg = depth_from_velodyne(&pts, &calib, 5, 8, 12)
            .unwrap_err()
            .to_string();
        assert!(msg.contains("camera index 5"), "{msg}");
    }

    #[test]
    fn a_non_finite_point_is_an_error_naming_the_file_and_point() {
        let dir = tempfile::tempdir().unwrap();
        for (index, bad) in [(1, f32::NAN), (2, f32::INFINITY), (0, f32::NEG_INFINITY)] {
            let p = dir.path().join(format!("scan{index}.bin"));
            let mut pts = vec![[1.0, 2.0, 3.0, 0.5]; 3];
            pts[index][index % 4] = bad;
            write_velodyne(&p, &pts).unwrap();
            let e = read_velodyne(&p).unwrap_err();
            assert!(
                matches!(e, DataError::VelodyneNonFinite { index: i, .. } if i == index),
                "{e}"
            );
            let msg = e.to_string();
            assert!(
                msg.starts_with(&format!(
                    "{}: point {index} has a non-finite value",
                    p.display()
                )),
                "{msg}"
            );
        }
    }

    #[test]
    fn an_unwritable_gt_cache_names_its_path_and_the_cache_dir_flag() {
        let dir = tempfile::tempdir().unwrap();
        let root = dir.path();
        let date = root.join("2011_09_26");
        let drive = date.join("2011_09_26_drive_0001_sync");
        std::fs::create_dir_all(drive.join("velodyne_points/data")).unwrap();
        write_calib_files(&date);
        let frame = TestFrame {
            date: "2011_09_26".into(),
            drive: "2011_09_26_drive_0001_sync".into(),
            camera: 2,
            frame: 0,
        };
        write_velodyne(&root.join(frame.velodyne_path()), &[[10.0, 0.0, 0.0, 1.0]]).unwrap();
        // A folder under a plain file cannot be created, also as root (a chmod'ed read-only
        // dataset is writable by root).
        let file = root.join("plain_file");
        std::fs::write(&file, b"").unwrap();
        let cache = file.join("cache");
        let e = gt_depths(root, std::slice::from_ref(&frame), Some(&cache)).unwrap_err();
        assert!(matches!(e, DataError::CacheWrite { .. }), "{e}");
        let msg = e.to_string();
        assert!(
            msg.starts_with(&format!(
                "cannot write the ground-truth depth cache {}",
                cache.display()
            )) && msg.contains("--cache-dir DIR"),
            "{msg}"
        );
    }

    #[test]
    fn bin_round_trip_and_bad_size() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("0000000000.bin");
        let pts = vec![[1.0, -2.0, 3.5, 0.25], [4.0, 5.0, 6.0, 0.0]];
        write_velodyne(&p, &pts).unwrap();
        assert_eq!(std::fs::metadata(&p).unwrap().len(), 32);
        assert_eq!(read_velodyne(&p).unwrap(), pts);
        let bad = dir.path().join("0000000001.bin");
        std::fs::write(&bad, [0u8; 20]).unwrap();
        let msg = read_velodyne(&bad).unwrap_err().to_string();
        assert!(
            msg.contains("0000000001.bin") && msg.contains("multiple of 16"),
            "{msg}"
        );
        let msg = read_velodyne(&dir.path().join("x.bin"))
            .unwrap_err()
            .to_string();
        assert!(msg.contains("x.bin"), "{msg}");
    }

    fn write_calib_files(date_dir: &Path) {
        let mut c2c = String::from("calib_time: 09-Jan-2012 13:57:47\ncorner_dist: 9.950000e-02\n");
        for i in 0..4 {
            c2c += &format!(
                "S_{i:02}: 12 8\nK_{i:02}: 1 0 0 0 1 0 0 0 1\nD_{i:02}: 0 0 0 0 0\nR_{i:02}: 1 0 0 0 1 0 0 0 1\n\
T_{i:02}: 0 0 0\nS_rect_{i:02}: 12 8\nR_rect_{i:02}: 1 0 0 0 1 0 0 0 1\nP_rect_{i:02}: 10 0 5 0 0 10 4 0 0 0 1 0\n"
            );
        }
        std::fs::write(date_dir.join("calib_cam_to_cam.txt"), c2c).unwrap();
        std::fs::write(
            date_dir.join("calib_velo_to_cam.txt"),
            "calib_time: 15-Mar-2012 11:37:16\nR: 0 -1 0 0 0 -1 1 0 0\nT: 0 0 0\ndelta_f: 0 0\ndelta_c: 0 0\n",
        )
        .unwrap();
    }

    #[test]
    fn gt_cache_is_written_once_and_reread() {
        let dir = tempfile::tempdir().unwrap();
        let root = dir.path();
        let date = root.join("2011_09_26");
        let drive = date.join("2011_09_26_drive_0001_sync");
        std::fs::create_dir_all(drive.join("velodyne_points/data")).unwrap();
        write_calib_files(&date);
        let frames: Vec<TestFrame> = (0..2)
            .map(|i| TestFrame {
                date: "2011_09_26".into(),
                drive: "2011_09_26_drive_0001_sync".into(),
                camera: 2,
                frame: i,
            })
            .collect();
        for (i, f) in frames.iter().enumerate() {
            let x = 10.0 + i as f32;
            write_velodyne(
                &root.join(f.velodyne_path()),
                &[[x, 0.0, 0.0, 1.0], [x, -2.0, -1.0, 1.0]],
            )
            .unwrap();
        }
        let first = gt_depths(root, &frames, None).unwrap();
        assert!(!first.from_cache);
        assert!(first.cache_file.starts_with(root.join(".vo-cache")));
        assert_eq!(first.maps.len(), 2);
        assert_eq!(first.maps[1].get(3, 4), 11.0);
        assert_eq!((first.maps[0].height, first.maps[0].width), (8, 12));
        // Remove the scans: the second call can only succeed by reading the cache.
        std::fs::remove_dir_all(drive.join("velodyne_points")).unwrap();
        let second = gt_depths(root, &frames, None).unwrap();
        assert!(second.from_cache);
        assert_eq!(second.maps, first.maps);
        // A different list has a different cache and is recomputed (and fails on missing scans).
        let msg = gt_depths(root, &frames[..1], None).unwrap_err().to_string();
        assert!(msg.contains("0000000000.bin"), "{msg}");
        // A corrupt cache is not trusted.
        std::fs::write(&first.cache_file, b"VOGTD001garbage").unwrap();
        assert!(gt_depths(root, &frames, None).is_err());
    }

    /// Sets a file's modification time, so the test does not depend on the clock's granularity.
    fn touch(path: &Path, secs: u64) {
        let f = std::fs::OpenOptions::new().append(true).open(path).unwrap();
        f.set_modified(std::time::UNIX_EPOCH + std::time::Duration::from_secs(secs))
            .unwrap();
    }

    #[test]
    fn a_changed_scan_or_calibration_invalidates_the_cached_gt_depth() {
        let dir = tempfile::tempdir().unwrap();
        let root = dir.path();
        let date = root.join("2011_09_26");
        let drive = date.join("2011_09_26_drive_0001_sync");
        std::fs::create_dir_all(drive.join("velodyne_points/data")).unwrap();
        write_calib_files(&date);
        let frame = TestFrame {
            date: "2011_09_26".into(),
            drive: "2011_09_26_drive_0001_sync".into(),
            camera: 2,
            frame: 0,
        };
        let frames = [frame];
        let scan = root.join(frames[0].velodyne_path());
        write_velodyne(&scan, &[[10.0, 0.0, 0.0, 1.0]]).unwrap();
        touch(&scan, 1_000);
        let first = gt_depths(root, &frames, None).unwrap();
        assert!(!first.from_cache);
        assert_eq!(first.maps[0].get(3, 4), 10.0);
        assert!(gt_depths(root, &frames, None).unwrap().from_cache);

        // Same path, new content (same size: the modification time tells them apart).
        write_velodyne(&scan, &[[12.0, 0.0, 0.0, 1.0]]).unwrap();
        touch(&scan, 2_000);
        let second = gt_depths(root, &frames, None).unwrap();
        assert!(
            !second.from_cache,
            "a rewritten scan reused the stale cache"
        );
        assert_eq!(second.maps[0].get(3, 4), 12.0);
        assert_eq!(second.cache_file, first.cache_file);
        assert!(gt_depths(root, &frames, None).unwrap().from_cache);

        // A rewritten calibration invalidates it too.
        let c2c = date.join("calib_cam_to_cam.txt");
        let text = std::fs::read_to_string(&c2c).unwrap();
        std::fs::write(&c2c, text + "\n").unwrap();
        assert!(!gt_depths(root, &frames, None).unwrap().from_cache);
        touch(&date.join("calib_velo_to_cam.txt"), 3_000);
        assert!(!gt_depths(root, &frames, None).unwrap().from_cache);
        assert!(gt_depths(root, &frames, None).unwrap().from_cache);
    }
}
