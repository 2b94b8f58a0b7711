"""The CT-VAM network in plain torch: DINOv3 backbone taps, wrist-query fusion, the TARS decoder, the model, augmentation."""
