//! vo-train: the losses and optimiser of PROTOCOLS.md §5, the trainer and run directories.
