"""piezo-ilc service: the daemon, alpha-domain learning, persistence, Zenoh and the CLI."""
