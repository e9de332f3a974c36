"""Networks (RNN family, Mamba) and the UWBLocalizer LightningModule."""
