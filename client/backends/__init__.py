"""Hardware and simulated device backends (hardware SDKs are imported only inside their modules)."""
