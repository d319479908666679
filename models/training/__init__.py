"""Training: the synthetic KITTI-format scene generator, the dataset reader, targets, losses and the loop."""
