"""The wire contracts: CAN frames (one definition for both ends), the bus factory, zenoh schemas."""
