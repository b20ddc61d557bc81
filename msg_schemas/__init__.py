"""How every record of the node graph maps onto common_interfaces messages (no custom .msg)."""
