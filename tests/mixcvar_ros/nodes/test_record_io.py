"""The records glue: an in-process record is checked against what its bytes decode to."""

import numpy as np
import pytest

from mixcvar_ros.nodes.bus import Payload
from mixcvar_ros.nodes.records import check_record, serializer
from msg_schemas.codec import SchemaError
from msg_schemas.records import StateBatch


def test_a_record_that_differs_from_its_bytes_is_refused():
    """A float32 observation would reach local readers as float32 but DDS readers as float64."""
    state = StateBatch(3, np.array([True]), np.array([0]), np.array([0]), np.array([-1]), -1,
                       np.array([[0.25, 0.5]], dtype=np.float32))
    with pytest.raises(SchemaError, match='differs from what its bytes decode to'):
        check_record('state', Payload(state, serializer('state')))
    check_record('state', Payload(state._replace(obs=state.obs.astype(float)),
                                  serializer('state')))
