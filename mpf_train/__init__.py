"""The training / evaluation framework: data sources, store, DataModule, LightningModules."""
