"""The executables' command lines: every parameter they know, checks of what was given, --help.

rclpy accepts `-p` names no node declares, params-file keys of no node, and arguments outside
`--ros-args`, and ignores them; a misspelled `max_update` then runs the full budget. Before
rclpy starts, `check_command_line` refuses those with the close matches, and passes an integer
written for a floating-point parameter (`-p lr:=1`) on as 1.0. `help_text` lists every
parameter of every node an executable hosts, with the value it will use for the chosen
experiment, its range and whether it can change while running.
"""

from __future__ import annotations

import difflib
import importlib
import sys
import textwrap
from collections.abc import Sequence
from pathlib import Path
from typing import Any, NamedTuple

import yaml
from rclpy.utilities import remove_ros_args

from mixcvar_ros.core.experiment import LIVE_PARAMETERS, domain_parameters
from mixcvar_ros.nodes.params import (EXECUTOR, FIELDS, PEER_TIMEOUT, NodeParam, field_default,
                                      range_text)

# Each node: where its class lives, the experiment fields it declares (None: all of them),
# and whether it watches peers (peer_timeout).
NODES = {
    'learner': ('mixcvar_ros.nodes.learner', None, True),
    'sim_bridge': ('mixcvar_ros.nodes.sim_bridge', 'SHARED', True),
    'policy': ('mixcvar_ros.nodes.policy', 'SHARED', True),
    'rollout': ('mixcvar_ros.nodes.rollout', 'SHARED', True),
    'iql': ('mixcvar_ros.nodes.iql', 'SHARED', True),
    'replay': ('mixcvar_ros.nodes.bag_player', (), False),
    'live_view': ('mixcvar_ros.nodes.live_view', 'SHARED', False),
}
HOSTED_BY_DEFAULT = ('sim_bridge', 'policy', 'rollout', 'iql')
HOSTABLE = (*HOSTED_BY_DEFAULT, 'live_view')
# What rclpy declares on every node itself (a `param dump` lists them too).
ROS_PARAMETERS = ('use_sim_time', 'start_type_description_service')


class Known(NamedTuple):
    """One parameter a node declares: its name, default, description, range, liveness."""

    name: str
    default: Any
    description: str
    range: str
    live: bool
    floating: bool


def node_parameters(node: str) -> list[Known]:
    """Return every parameter a node declares (experiment fields first, then its own)."""
    module_name, shared, watches = NODES[node]
    module = importlib.import_module(module_name)
    names = (list(FIELDS) if shared is None else
             list(getattr(module, shared)) if isinstance(shared, str) else list(shared))
    if isinstance(shared, str):
        names = ['experiment', *names]          # declare_experiment declares it first
    out = []
    for name in names:
        meta = FIELDS[name].metadata
        text = meta['description']
        if 'choices' in meta:
            text += f' (one of: {", ".join(repr(c) for c in meta["choices"])})'
        span = range_text(meta['min'], meta['max']) if 'min' in meta else ''
        out.append(Known(name, field_default(name), text, span,
                         node == 'learner' and name in LIVE_PARAMETERS,
                         FIELDS[name].type == 'float'))
    own: list[NodeParam] = list(getattr(module, 'PARAMETERS', ()))
    own += [PEER_TIMEOUT] if watches else []
    own += [EXECUTOR]
    for param in own:
        out.append(Known(param.name, param.default, param.description, param.range_text(),
                         not param.read_only, isinstance(param.default, float)))
    return out


def every_parameter() -> set[str]:
    """Return the names any node of the package declares."""
    return {k.name for node in NODES for k in node_parameters(node)} | set(ROS_PARAMETERS)


class CommandLine(NamedTuple):
    """What a command line gives: -p assignments, params files, other arguments."""

    assignments: dict[str, str]        # -p NAME:=VALUE (text as given)
    files: list[tuple[str, dict]]      # (path, its mapping of node sections)
    stray: list[str]                   # arguments outside --ros-args
    argv: tuple[str, ...] = ()         # the command line with each params file resolved


def parse(argv: Sequence[str]) -> CommandLine:
    """Split a command line (argv[0] is the program) into what it gives; ValueError if bad."""
    args = list(argv)
    assignments, files = {}, []
    in_ros = False
    i = 1
    while i < len(args):
        arg = args[i]
        if arg == '--ros-args':
            in_ros = True
        elif arg == '--':
            in_ros = False
        elif in_ros and arg in ('-p', '--param'):
            if i + 1 >= len(args) or ':=' not in args[i + 1]:
                raise ValueError(f'{arg} needs NAME:=VALUE')
            name, _, text = args[i + 1].partition(':=')
            assignments[name.rpartition(':')[2]] = text     # node:name applies to one node
            i += 1
        elif in_ros and arg == '--params-file':
            if i + 1 >= len(args):
                raise ValueError('--params-file needs a file name')
            args[i + 1] = str(resolve_params_file(args[i + 1]))
            files.append((args[i + 1], read_params_file(args[i + 1])))
            i += 1
        i += 1
    try:
        stray = [a for a in remove_ros_args([a for a in args if a not in ('-h', '--help')])[1:]]
    except Exception as exc:    # rclpy's RCLInvalidROSArgsError
        raise ValueError(f'invalid ROS arguments: {exc}') from None
    return CommandLine(assignments, files, stray, tuple(args))


def resolve_params_file(path: str) -> Path:
    """Return the params file a --params-file argument names; ValueError saying where it looked.

    A path that exists is taken as it is. A bare name (`lunar_lander.yaml`, `lunar_lander`) or
    `config/<name>` that does not exist here is the package's own params YAML: config/ of a
    source checkout, else the installed share/mixcvar_ros/config, so the README's commands work
    from any directory.
    """
    given = Path(path)
    if given.exists():
        return given
    looked = [given.absolute()]
    if not given.is_absolute() and given.parent in (Path('.'), Path('config')):
        from mixcvar_ros.core.errors import CoreInputError
        from mixcvar_ros.core.experiment import config_dir
        try:
            folder = config_dir()
        except CoreInputError:
            folder = None
        names = [given.name] + ([] if given.suffix else [given.name + '.yaml'])
        for name in names if folder is not None else ():
            if (folder / name).is_file():
                return folder / name
            looked.append(folder / name)
    raise ValueError(f'cannot read the params file {path}: no such file (looked in '
                     f'{", ".join(str(p) for p in looked)})')


def read_params_file(path: str) -> dict:
    """Return a params file's node sections; ValueError naming what is wrong with it."""
    try:
        document = yaml.safe_load(Path(path).read_text())
    except OSError as exc:
        raise ValueError(f'cannot read the params file {path}: {exc.strerror}') from None
    except (yaml.YAMLError, ValueError) as exc:
        detail = ' '.join(str(exc).split())      # one line
        raise ValueError(f'the params file {path} is not YAML: {detail}') from None
    if not isinstance(document, dict) or not document or not all(
            isinstance(section, dict) and isinstance(section.get('ros__parameters'), dict)
            for section in document.values()):
        raise ValueError(f'the params file {path} must map node names (or /**) to '
                         f'{{ros__parameters: {{...}}}} sections, as config/*.yaml do')
    return document


def _unknown(name: str, candidates: set[str], what: str) -> ValueError:
    close = difflib.get_close_matches(name, sorted(candidates), n=2)
    hint = f'; did you mean {" or ".join(close)}?' if close else ''
    return ValueError(f'{what} {name!r}{hint}')


def hosted_nodes(executable: str, line: CommandLine) -> list[str]:
    """Return the nodes the executable's process runs (the learner: its `nodes` too)."""
    if executable != 'learner':
        return [executable]
    value, view = line.assignments.get('nodes'), line.assignments.get('live_view', False)
    for _, document in line.files:
        for section, body in document.items():
            if section.rsplit('/', 1)[-1] in ('learner', '**', '*'):
                value = body['ros__parameters'].get('nodes', value)
                view = body['ros__parameters'].get('live_view', view)
    if isinstance(value, str):
        value = yaml.safe_load(value)
    hosted = list(HOSTED_BY_DEFAULT) if value is None else list(value or [])
    if (yaml.safe_load(view) if isinstance(view, str) else view) is True:
        hosted.append('live_view')
    return ['learner', *dict.fromkeys(n for n in hosted if n in HOSTABLE)]


def check_command_line(executable: str, argv: Sequence[str],
                       warn=lambda line: sys.stderr.write(line + '\n')) -> list[str]:
    """Refuse unknown parameters, params-file keys and stray arguments; return the argv.

    A `-p` name or params-file key must be a parameter of some node of the package (one
    command line or file often configures every process of a graph); a node's own parameter
    that no node of this process declares is named in a warning, since it has no effect
    here (experiment fields are for every node, as in the /** section). An integer
    given with -p for a floating-point parameter is passed on as a float; in a params file it
    is refused with what to write.
    """
    line = parse(argv)
    if line.stray:
        raise ValueError(f'unexpected argument {line.stray[0]!r}: parameters go after '
                         f'--ros-args, as in `{executable} --ros-args -p NAME:=VALUE`')
    here = {k.name: k for node in hosted_nodes(executable, line) for k in node_parameters(node)}
    everywhere = every_parameter()
    for name in line.assignments:
        if (name in here or name in ROS_PARAMETERS or name in FIELDS
                or name.startswith('qos_overrides.')):
            continue        # an experiment field is for every node: like the /** section
        if name in everywhere:
            warn(f'{executable}: -p {name} is not a parameter of the nodes this process runs '
                 f'({", ".join(hosted_nodes(executable, line))}): it has no effect here')
            continue
        raise _unknown(name, set(here) | everywhere, '-p: no parameter')
    floating = {name for name, k in here.items() if k.floating}
    for path, document in line.files:
        for section, body in document.items():
            node = section.rsplit('/', 1)[-1]
            if node not in NODES and '*' not in node:
                raise _unknown(section, set(NODES) | {'/**'}, f'{path}: no node section')
            for name, value in body['ros__parameters'].items():
                if name not in everywhere and not name.startswith('qos_overrides'):
                    raise _unknown(name, everywhere, f'{path}: {section}: no parameter')
                if (name in floating and isinstance(value, int)
                        and not isinstance(value, bool)):
                    raise ValueError(f'{path}: {section}: {name} is a floating-point '
                                     f'parameter: write {value}.0, not {value}')
    out = list(line.argv)          # a bare params-file name: the package's own YAML
    bare = []
    for i, arg in enumerate(out[:-1]):
        if arg in ('-p', '--param') and ':=' in out[i + 1]:
            name, _, text = out[i + 1].partition(':=')
            if name.rpartition(':')[2] in floating and _is_int(text):
                out[i + 1] = f'{name}:={int(text)}.0'
            if ':' not in name:
                bare.append(out[i + 1])
    extra = _over_node_sections(bare, line.files)
    return out + (['--ros-args', *extra] if extra else [])


def _over_node_sections(assignments: list[str], files: list[tuple[str, dict]]) -> list[str]:
    """Return `-p node:name:=value` for each bare -p that a file's node section also sets.

    rcl gives a params file's `learner:` section precedence over a bare `-p` (a `/**`
    value) whatever their order, so `--params-file X -p max_updates:=2` would keep X's value;
    the explicit -p wins here, as the help says.
    """
    extra = []
    for assignment in assignments:
        name = assignment.partition(':=')[0]
        for node in sorted({section.rsplit('/', 1)[-1] for _, document in files
                            for section, body in document.items()
                            if '*' not in section
                            and name in (body.get('ros__parameters') or {})}):
            extra += ['-p', f'{node}:{assignment}']
    return extra


def _is_int(text: str) -> bool:
    try:
        value = yaml.safe_load(text)
    except yaml.YAMLError:
        return False
    return isinstance(value, int) and not isinstance(value, bool)


def help_text(executable: str, doc: str, argv: Sequence[str]) -> str:
    """Return --help: usage, what the executable does, every parameter with its value here."""
    try:
        line = parse(argv)
    except ValueError:
        line = CommandLine({}, [], [])
    experiment = yaml.safe_load(line.assignments.get('experiment', 'null')) or next(
        (body['ros__parameters']['experiment'] for _, doc_ in line.files
         for body in doc_.values() if 'experiment' in body['ros__parameters']), 'maze')
    try:
        yaml_values = domain_parameters(experiment)
    except Exception:            # an unknown experiment: show the plain defaults
        yaml_values = {}
    lines = [f'usage: ros2 run mixcvar_ros {executable} [--ros-args -p NAME:=VALUE ... '
             f'| --params-file FILE]', '', doc.strip(), '']
    nodes = hosted_nodes(executable, line)
    lines += textwrap.wrap(f'parameters, with the values this command line gives them for '
                           f'experiment {experiment!r} ([live]: can change while running; the '
                           f'others are read at start):', 96)
    seen: set[str] = set()
    for node in nodes:
        fresh = [k for k in node_parameters(node) if k.name not in seen]
        if not fresh:
            continue
        lines.append('')
        lines.append(f'{node}:' if node == executable else f'{node} (hosted):')
        for known in fresh:
            seen.add(known.name)
            value: Any = known.default
            if known.name in yaml_values:
                value = yaml_values[known.name]
            if known.name in line.assignments:
                value = line.assignments[known.name]
            flag = ' [live]' if known.live else ''
            given = ' (given)' if known.name in line.assignments else ''
            lines.append(f'  {known.name} = {value!r}{given}{known.range}{flag}')
            lines += textwrap.wrap(known.description, 96, initial_indent=' ' * 6,
                                   subsequent_indent=' ' * 6)
    return '\n'.join(lines) + '\n'
