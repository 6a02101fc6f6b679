"""Reference networks: ResNet encoder, depth, pose and flow decoders, VGG features, a registry."""
