//! vo-data: KITTI readers, velodyne ground truth, splits, the synthetic world and the loader
//! (PROTOCOLS.md §5–7).
