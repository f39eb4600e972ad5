//! KITTI raw drives (docs/protocols.md §6): `DATE/DATE_drive_DDDD_sync/{image_02/data/%010d.png,
//! velodyne_points/data/%010d.bin}` with `DATE/calib_cam_to_cam.txt` and
//! `DATE/calib_velo_to_cam.txt`.

use std::path::{Path, PathBuf};

use vo_geometry::Intrinsics;

use crate::calib::RawCalib;
use crate::error::{DataError, Result};
use crate::image_io::{load_rgb, RgbImage};
use crate::odometry::count_contiguous_frames;
use crate::splits::scene_of_drive;
use crate::velodyne::read_velodyne;

/// The full drive folder name for `drive` given as `DDDD`, `DATE_drive_DDDD` or
/// `DATE_drive_DDDD_sync`.
pub fn drive_folder_name(date: &str, drive: &str) -> String {
    if drive.len() == 4 && drive.chars().all(|c| c.is_ascii_digit()) {
        format!("{date}_drive_{drive}_sync")
    } else if drive.ends_with("_sync") {
        drive.to_string()
    } else {
        format!("{drive}_sync")
    }
}

/// Every synchronised drive under a raw root (`DATE/DATE_drive_DDDD_sync`), sorted by name.
pub fn list_drives(root: &Path) -> Result<Vec<String>> {
    let mut out = Vec::new();
    let dates = std::fs::read_dir(root).map_err(|e| DataError::io(root, e))?;
    for date in dates {
        let date = date.map_err(|e| DataError::io(root, e))?;
        let Some(name) = date.file_name().to_str().map(str::to_string) else {
            continue;
        };
        let path = date.path();
        if name.len() != 10 || !path.is_dir() {
            continue;
        }
        for drive in std::fs::read_dir(&path).map_err(|e| DataError::io(&path, e))? {
            let drive = drive.map_err(|e| DataError::io(&path, e))?;
            if let Some(d) = drive.file_name().to_str() {
                if d.starts_with(&name) && d.contains("_drive_") && d.ends_with("_sync") {
                    out.push(d.to_string());
                }
            }
        }
    }
    out.sort();
    Ok(out)
}

/// One synchronised raw drive, read through its left colour camera (`image_02`).
#[derive(Debug, Clone)]
pub struct RawDrive {
    date: String,
    drive: String,
    dir: PathBuf,
    calib: RawCalib,
    len: usize,
    /// The frames' extension (`png`, or `jpg`/`jpeg` for drives stored as JPEG).
    ext: &'static str,
}

impl RawDrive {
    /// Opens `root/DATE/<drive>` (see [`drive_folder_name`] for the accepted spellings) and
    /// reads the date's two calibration files.
    pub fn open(root: &Path, date: &str, drive: &str) -> Result<Self> {
        let drive = drive_folder_name(date, drive);
        if !drive.starts_with(date) {
            return Err(DataError::Config(format!(
                "drive `{drive}` does not belong to date `{date}`"
            )));
        }
        let date_dir = root.join(date);
        let dir = date_dir.join(&drive);
        let calib = RawCalib::read(&date_dir)?;
        let image_dir = dir.join("image_02").join("data");
        let ext = crate::image_io::frame_extension(&image_dir, "0000000000");
        let len = count_contiguous_frames(
            &image_dir,
            |n| {
                let stem = n.strip_suffix(ext)?.strip_suffix('.')?;
                (stem.len() == 10).then(|| stem.parse().ok()).flatten()
            },
            |i| format!("{i:010}.{ext}"),
        )?;
        if len == 0 {
            return Err(DataError::invalid(
                &image_dir,
                "no %010d.png (or .jpg) images",
            ));
        }
        Ok(RawDrive {
            date: date.to_string(),
            drive,
            dir,
            calib,
            len,
            ext,
        })
    }

    /// Opens a drive named `DATE_drive_DDDD[_sync]`, taking the date from its first 10 characters.
    pub fn open_named(root: &Path, drive: &str) -> Result<Self> {
        let date = drive
            .get(..10)
            .filter(|_| drive[10..].starts_with("_drive_"))
            .ok_or_else(|| {
                DataError::Config(format!(
                    "`{drive}` is not a drive name like `2011_09_26_drive_0001_sync`"
                ))
            })?;
        Self::open(root, date, drive)
    }

    /// The recording date, e.g. `2011_09_26`.
    pub fn date(&self) -> &str {
        &self.date
    }

    /// The drive folder name, e.g. `2011_09_26_drive_0001_sync`.
    pub fn drive(&self) -> &str {
        &self.drive
    }

    /// The scene name used by split lists, e.g. `2011_09_26_drive_0001`.
    pub fn scene(&self) -> &str {
        scene_of_drive(&self.drive)
    }

    /// Number of frames.
    pub fn len(&self) -> usize {
        self.len
    }

    /// Whether the drive has no frames (never true for an opened drive).
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Path of colour image `i` of camera 2 (`.png`, or `.jpg` where the drive is JPEG).
    pub fn image_path(&self, i: usize) -> PathBuf {
        self.dir
            .join("image_02/data")
            .join(format!("{i:010}.{}", self.ext))
    }

    /// Path of velodyne scan `i`.
    pub fn velodyne_path(&self, i: usize) -> PathBuf {
        self.dir
            .join("velodyne_points/data")
            .join(format!("{i:010}.bin"))
    }

    /// Decodes colour image `i`.
    pub fn load_image(&self, i: usize) -> Result<RgbImage> {
        load_rgb(&self.image_path(i))
    }

    /// Reads velodyne scan `i`.
    pub fn load_velodyne(&self, i: usize) -> Result<Vec<[f32; 4]>> {
        read_velodyne(&self.velodyne_path(i))
    }

    /// The date's calibration.
    pub fn calib(&self) -> &RawCalib {
        &self.calib
    }

    /// Intrinsics of camera 2 after rectification (`P_rect_02[:3,:3]`) at full resolution.
    pub fn intrinsics(&self) -> Intrinsics {
        Intrinsics::from_projection(&self.calib.cam_to_cam.cams[2].p_rect)
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    pub(crate) fn write_calib(date_dir: &Path) {
        let mut c2c = String::from("calib_time: 09-Jan-2012 13:57:47\ncorner_dist: 9.950000e-02\n");
        for i in 0..4 {
            c2c += &format!(
                "S_{i:02}: 1.392000e+03 5.120000e+02\nK_{i:02}: 9.8e+02 0 6.9e+02 0 9.7e+02 2.4e+02 0 0 1\n\
D_{i:02}: -3.7e-01 2.0e-01 2.2e-03 1.3e-03 -7.5e-02\nR_{i:02}: 1 0 0 0 1 0 0 0 1\nT_{i:02}: {t} 0 0\n\
S_rect_{i:02}: 1.242000e+03 3.750000e+02\nR_rect_{i:02}: 1 0 0 0 1 0 0 0 1\n\
P_rect_{i:02}: 7.215377e+02 0 6.095593e+02 {p} 0 7.215377e+02 1.728540e+02 0 0 0 1 0\n",
                t = -0.5 * i as f64,
                p = 44.0 * i as f64
            );
        }
        std::fs::write(date_dir.join("calib_cam_to_cam.txt"), c2c).unwrap();
        std::fs::write(
            date_dir.join("calib_velo_to_cam.txt"),
            "calib_time: 15-Mar-2012 11:37:16\nR: 7.5e-03 -9.9e-01 -6.1e-04 1.4e-02 7.2e-04 -9.9e-01 9.9e-01 7.5e-03 1.4e-02\n\
T: -4.0e-03 -7.6e-02 -2.7e-01\ndelta_f: 0 0\ndelta_c: 0 0\n",
        )
        .unwrap();
    }

    /// Writes `root/DATE/DRIVE` with `n` images `w`×`h` (red = 10·i + x) and calibration.
    pub(crate) fn write_drive(root: &Path, drive: &str, n: usize, w: u32, h: u32) {
        let date_dir = root.join(&drive[..10]);
        let dir = date_dir.join(drive).join("image_02/data");
        std::fs::create_dir_all(&dir).unwrap();
        write_calib(&date_dir);
        for i in 0..n {
            let img = image::RgbImage::from_fn(w, h, |x, y| {
                image::Rgb([(10 * i as u32 + x).min(255) as u8, y as u8, 0])
            });
            img.save(dir.join(format!("{i:010}.png"))).unwrap();
        }
    }

    #[test]
    fn opens_a_jpeg_drive() {
        let dir = tempfile::tempdir().unwrap();
        let drive = "2011_09_26_drive_0001_sync";
        write_drive(dir.path(), drive, 3, 16, 8);
        let data = dir
            .path()
            .join("2011_09_26")
            .join(drive)
            .join("image_02/data");
        crate::odometry::tests::pngs_to_jpegs(&data);
        let d = RawDrive::open_named(dir.path(), drive).unwrap();
        assert_eq!(d.len(), 3);
        assert!(d.image_path(2).ends_with("image_02/data/0000000002.jpg"));
        assert_eq!(
            crate::image_io::load_rgb(&d.image_path(2)).unwrap().height,
            8
        );
    }

    #[test]
    fn opens_a_drive_by_any_name() {
        let dir = tempfile::tempdir().unwrap();
        write_drive(dir.path(), "2011_09_26_drive_0001_sync", 3, 6, 4);
        for name in [
            "0001",
            "2011_09_26_drive_0001",
            "2011_09_26_drive_0001_sync",
        ] {
            let d = RawDrive::open(dir.path(), "2011_09_26", name).unwrap();
            assert_eq!(d.drive(), "2011_09_26_drive_0001_sync");
            assert_eq!(d.len(), 3);
        }
        write_drive(dir.path(), "2011_09_28_drive_0002_sync", 1, 6, 4);
        assert_eq!(
            list_drives(dir.path()).unwrap(),
            vec!["2011_09_26_drive_0001_sync", "2011_09_28_drive_0002_sync"]
        );
        let msg = list_drives(&dir.path().join("nowhere"))
            .unwrap_err()
            .to_string();
        assert!(msg.contains("nowhere"), "{msg}");
        let d = RawDrive::open_named(dir.path(), "2011_09_26_drive_0001_sync").unwrap();
        assert_eq!(d.scene(), "2011_09_26_drive_0001");
        assert_eq!(d.date(), "2011_09_26");
        let k = d.intrinsics();
        assert_eq!((k.fx, k.cx, k.cy), (721.5377, 609.5593, 172.854));
        assert_eq!(d.calib().cam_to_cam.cams[3].t[0], -1.5);
        assert_eq!(d.calib().cam_to_cam.calib_time, "09-Jan-2012 13:57:47");
        assert_eq!(d.calib().cam_to_cam.corner_dist, 0.0995);
        assert_eq!(d.calib().velo_to_cam.t, [-4.0e-03, -7.6e-02, -2.7e-01]);
        assert!(d
            .velodyne_path(2)
            .ends_with("velodyne_points/data/0000000002.bin"));
        assert_eq!(d.load_image(1).unwrap().width, 6);
        let msg = d.load_velodyne(0).unwrap_err().to_string();
        assert!(msg.contains("0000000000.bin"), "{msg}");
    }

    #[test]
    fn bad_drives_are_errors_naming_the_file() {
        let dir = tempfile::tempdir().unwrap();
        write_drive(dir.path(), "2011_09_26_drive_0001_sync", 2, 6, 4);
        let msg = RawDrive::open_named(dir.path(), "nonsense")
            .unwrap_err()
            .to_string();
        assert!(msg.contains("nonsense"), "{msg}");
        let msg = RawDrive::open(dir.path(), "2011_09_26", "0002")
            .unwrap_err()
            .to_string();
        assert!(msg.contains("2011_09_26_drive_0002_sync"), "{msg}");
        let c2c = dir.path().join("2011_09_26/calib_cam_to_cam.txt");
        let text = std::fs::read_to_string(&c2c).unwrap();
        std::fs::write(
            &c2c,
            text.replace("P_rect_02: 7.215377e+02 0", "P_rect_02: 7.215377e+02"),
        )
        .unwrap();
        let msg = RawDrive::open(dir.path(), "2011_09_26", "0001")
            .unwrap_err()
            .to_string();
        assert!(
            msg.contains("calib_cam_to_cam.txt:") && msg.contains("P_rect_02"),
            "{msg}"
        );
        std::fs::remove_file(dir.path().join("2011_09_26/calib_velo_to_cam.txt")).unwrap();
        std::fs::write(&c2c, text).unwrap();
        let msg = RawDrive::open(dir.path(), "2011_09_26", "0001")
            .unwrap_err()
            .to_string();
        assert!(msg.contains("calib_velo_to_cam.txt"), "{msg}");
    }
}
