"""pushavoid_trl: avoid the rigid, push through the soft (TorchRL pipeline)."""
