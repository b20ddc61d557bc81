"""The codec's error classes: each names the topic, the field and what is wrong (no ROS)."""

from __future__ import annotations


class SchemaError(ValueError):
    """A record or message does not follow its schema; the text names topic, field, problem."""

    def __init__(self, topic: str, field: str, detail: str) -> None:
        """Keep the parts and format them as 'topic: field: detail'."""
        super().__init__(f'{topic}: {field}: {detail}')
        self.topic = topic
        self.field = field
        self.detail = detail

    def __reduce__(self):
        """Pickle through the three parts (the default would pass the formatted text)."""
        return type(self), (self.topic, self.field, self.detail)


class MessageTypeError(SchemaError):
    """The message is not of the topic's std_msgs type (or not a message at all)."""


class LayoutError(SchemaError):
    """MultiArrayLayout is wrong: dim count, labels, strides or data_offset."""


class SizeMismatchError(SchemaError):
    """Sizes disagree: data length vs layout, or array shapes within a record."""


class DTypeError(SchemaError):
    """An array or value has the wrong element type."""


class NonFiniteError(SchemaError):
    """NaN or inf where the schema requires finite values."""


class NotIntegralError(SchemaError):
    """An integer field carried as float64 is not a whole number."""


class ValueRangeError(SchemaError):
    """A value is outside its domain (negative seq, flag not 0/1, episodes < 1, ...)."""


class PayloadError(SchemaError):
    """Bytes that are not a valid safetensors payload of the expected kind (garbage bytes)."""
