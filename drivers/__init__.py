"""Board protocol (DBC, pure codec) and the host side of the CAN bus."""
