"""The package's executables: name -> "module:function".

The single list that `setup.py` turns into console scripts (what `ros2 run mixcvar_ros <name>`
finds under lib/mixcvar_ros/) and that `python -m mixcvar_ros <name>` dispatches on. Plain data:
setup.py reads it without importing the package.
"""

EXECUTABLES = {
    'learner': 'mixcvar_ros.nodes.learner:main',
    'sim_bridge': 'mixcvar_ros.nodes.sim_bridge:main',
    'policy': 'mixcvar_ros.nodes.policy:main',
    'rollout': 'mixcvar_ros.nodes.rollout:main',
    'iql': 'mixcvar_ros.nodes.iql:main',
    'replay': 'mixcvar_ros.nodes.bag_player:main',
    'reindex': 'mixcvar_ros.store.reindex:main',
    'evaluate': 'mixcvar_ros.experiments.evaluate:main',
    'live_view': 'mixcvar_ros.nodes.live_view:main',
    'controller': 'mixcvar_ros.nodes.controller:main',
    'robot_sim': 'mixcvar_ros.nodes.robot_sim:main',
}

# What `python -m mixcvar_ros` also runs, for the pip route that has no ros2 CLI: stand-ins for
# `ros2 node/param/topic`. Not console scripts (names like `echo` must not land on PATH).
TOOLS = {
    'topic': 'mixcvar_ros.nodes.tools:main',
    'node': 'mixcvar_ros.nodes.tools:main',
    'param': 'mixcvar_ros.nodes.tools:main',
    'status': 'mixcvar_ros.nodes.tools:main',
    'echo': 'mixcvar_ros.nodes.tools:main',
    'export': 'mixcvar_ros.experiments.export:main',
    'foxglove': 'mixcvar_ros.nodes.live_view:main',      # the live view, by what it serves
    'lifecycle': 'mixcvar_ros.nodes.tools.lifecycle:lifecycle_main',   # ros2 lifecycle get/set
}
