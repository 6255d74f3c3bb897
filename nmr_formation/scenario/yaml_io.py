"""Reading a scenario file within its bounds: at most `max_scenario_bytes`, at most `max_yaml_nodes` YAML nodes
with every alias expanded (counted without expanding them), no key twice in a mapping, no integer too long
to convert (nmr_formation/limits.py)."""
from __future__ import annotations

import math

import yaml

from .. import limits as bounds
from .checks import ScenarioError

# libyaml's parser when PyYAML has it (a 1 MB file in about 0.1 s instead of several), else PyYAML's own
_BaseLoader = getattr(yaml, 'CSafeLoader', yaml.SafeLoader)
MAX_INTEGER_DIGITS = 100        # longer YAML integers are refused before Python converts them


class _UniqueKeyLoader(_BaseLoader):
    """SafeLoader that refuses a mapping with the same key twice (PyYAML silently keeps the last) and an
    integer too long to be a number of a scenario (Python refuses to convert more than 4300 digits)."""


def _construct_mapping(loader, node, deep=False):
    seen = set()
    for key_node, _ in node.value:
        key = loader.construct_object(key_node, deep=deep)
        try:
            twice = key in seen
        except TypeError:                       # an unhashable key: SafeConstructor says so with its line
            break
        if twice:
            raise ScenarioError(str(key)[:100], f'appears twice in the same mapping (line {key_node.start_mark.line + 1})')
        seen.add(key)
    return yaml.SafeLoader.construct_mapping(loader, node, deep)


def _construct_int(loader, node):
    if len(node.value) > MAX_INTEGER_DIGITS:
        raise ScenarioError('', f'line {node.start_mark.line + 1}: an integer of {len(node.value):,} characters; '
                            f'a number in a scenario has at most {MAX_INTEGER_DIGITS} digits')
    return yaml.SafeLoader.construct_yaml_int(loader, node)


_UniqueKeyLoader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _construct_mapping)
_UniqueKeyLoader.add_constructor('tag:yaml.org,2002:int', _construct_int)


def _expanded_size(root, limit: float) -> int:
    """The number of YAML nodes of the document with every alias expanded, counted without expanding it (a
    node reached twice through an alias counts twice); ScenarioError beyond `limit` or on a recursive alias."""
    sizes: dict[int, int] = {}
    active: set[int] = set()

    def size(node) -> int:
        key = id(node)
        if key in sizes:
            return sizes[key]
        if key in active:
            raise ScenarioError('', f'line {node.start_mark.line + 1}: a recursive alias (a node that contains '
                                'itself); write the values out')
        n = 1
        if isinstance(node, (yaml.SequenceNode, yaml.MappingNode)):
            active.add(key)
            children = node.value if isinstance(node, yaml.SequenceNode) else [c for kv in node.value for c in kv]
            for child in children:
                n += size(child)
                if n > limit:
                    break
            active.discard(key)
        sizes[key] = n
        if n > limit:
            env = bounds.BOUNDS['max_yaml_nodes'].env
            raise bounds.BoundError(f'the document expands to more than {limit:,} YAML nodes (aliases expanded), '
                                    f'the bound max_yaml_nodes; raise it with the environment variable {env}=N')
        return n
    import sys
    old = sys.getrecursionlimit()
    sys.setrecursionlimit(max(old, 10000))
    try:
        return size(root)
    except RecursionError:
        raise ScenarioError('', 'the YAML nests deeper than a scenario can (thousands of levels)') from None
    finally:
        sys.setrecursionlimit(old)


# YAML nodes of one follower written out: what a `fleet:` counts against max_yaml_nodes for each it generates
FOLLOWER_YAML_NODES = _expanded_size(yaml.compose('{name: f1, parent: leader, separation: 1.0, bearing: 0.0, '
                                                  'pose: [0.0, 0.0, 0.0]}'), math.inf)


def read_bounded(path: str) -> str:
    """The file's text, reading at most the `max_scenario_bytes` bound (+1 to see that it is exceeded)."""
    limit = bounds.value('max_scenario_bytes')
    with open(path, 'rb') as fh:
        data = fh.read(limit + 1)
    if len(data) > limit:
        raise bounds.BoundError(f'the file has more than {limit:,} bytes, the bound of a scenario file '
                                f'(max_scenario_bytes); raise it with the environment variable '
                                f'{bounds.BOUNDS["max_scenario_bytes"].env}=N')
    return data.decode('utf-8')


def load_yaml(text: str):
    """The YAML document of `text`, within the `max_yaml_nodes` bound; ScenarioError or BoundError."""
    loader = _UniqueKeyLoader(text)
    try:
        node = loader.get_single_node()
        if node is None:
            return None
        _expanded_size(node, bounds.value('max_yaml_nodes'))
        return loader.construct_document(node)
    finally:
        loader.dispose()

