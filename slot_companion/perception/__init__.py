"""Frame sources, object detector, image features and the feature map."""
