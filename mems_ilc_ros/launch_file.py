"""The processes a ROS 2 XML launch file starts, without `ros2 launch`.

`ros2 launch mems_ilc_ros experiment.launch.xml` is what a ROS 2 install runs; `mems-ilc` starts the
same graph from the same file with `processes(launch_path, args)`, which reads exactly the subset of
the XML launch format the package's launch file uses and refuses everything else by name:

    <launch>                                     the root, no attributes
    <arg name= default= description=>            a launch argument; <choice value=/> children
    <let name= value=/>                          set a launch configuration
    <group>  (optional if=, unless=)             a scope for configurations and the namespace
    <push-ros-namespace namespace=/>             as launch_ros: relative names nest, '' pushes nothing
    <node pkg= exec= name= namespace= if= unless=>
        <param from="file.yaml"/>                 --params-file file.yaml
        <param name= value=/>                     -p name:=value (the value typed as YAML, as launch_ros does)
    $(var name)  $(find-pkg-share pkg)           the only substitutions

The command lines follow launch_ros's Node action: the executable, then `--ros-args`,
`-r __node:=NAME`, each parameter source in document order, and `-r __ns:=/NS` last. launch_ros
writes name/value parameters into a temporary `/**` parameter file; `-p` gives the node the same
values without leaving files behind. An argument that the file does not declare is refused (a typo
such as `namepsace:=` would otherwise do nothing).
"""
from __future__ import annotations

import os
import re
import shlex
import shutil
import sys
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field

import yaml

PACKAGE = "mems_ilc_ros"
LAUNCH_FILE = "experiment.launch.xml"

_ATTRS = {
    "launch": set(),
    "arg": {"name", "default", "description"},
    "choice": {"value"},
    "let": {"name", "value"},
    "group": {"if", "unless"},
    "push-ros-namespace": {"namespace"},
    "node": {"pkg", "exec", "name", "namespace", "if", "unless"},
    "param": {"from", "name", "value"},
}
_CHILDREN = {
    "launch": {"arg", "let", "group", "node", "push-ros-namespace"},
    "group": {"arg", "let", "group", "node", "push-ros-namespace"},
    "arg": {"choice"},
    "node": {"param"},
}


class LaunchError(ValueError):
    """The launch file or its arguments cannot be used; the message says where and why."""


@dataclass
class Proc:
    """One node process: what to run and with which ROS arguments."""

    name: str                     # node name (__node)
    namespace: str                # '' or an absolute namespace such as '/lab1'
    package: str
    executable: str               # the exec= name
    path: str                     # where it was found
    argv: list[str]               # path, --ros-args, ...
    params_files: list[str] = field(default_factory=list)
    params: dict = field(default_factory=dict)  # name/value parameters, typed

    @property
    def fqn(self) -> str:
        return (self.namespace.rstrip("/") + "/" + self.name) if self.namespace else "/" + self.name

    def command_line(self) -> str:
        return shlex.join(self.argv)


# ---------------------------------------------------------------- package lookups

def _source_checkout() -> str | None:
    """The source tree this module runs from, if it is one (an editable install has no ament index
    entry; its checkout holds launch/ and config/ where colcon installs them under share/)."""
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    return root if os.path.isfile(os.path.join(root, "package.xml")) else None


def find_package_share(pkg: str) -> str:
    """$(find-pkg-share pkg): the ament index first; for this package, else its source checkout."""
    try:
        from ament_index_python.packages import PackageNotFoundError, get_package_share_directory
        try:
            return get_package_share_directory(pkg)
        except (PackageNotFoundError, LookupError, ValueError, OSError):  # OSError: no AMENT_PREFIX_PATH
            pass
    except ImportError:
        pass
    if pkg == PACKAGE and _source_checkout():
        return _source_checkout()
    raise LaunchError(f"package {pkg!r} not found in the ament index (AMENT_PREFIX_PATH="
                      f"{os.environ.get('AMENT_PREFIX_PATH', '')!r})")


def find_executable(pkg: str, exe: str) -> str:
    """As `ros2 run pkg exe`: <prefix>/lib/<pkg>/<exe>; for this package, else beside this Python
    (a venv's bin/) or on PATH."""
    try:
        from ament_index_python.packages import PackageNotFoundError, get_package_prefix
        try:
            path = os.path.join(get_package_prefix(pkg), "lib", pkg, exe)
            if os.access(path, os.X_OK):
                return path
        except (PackageNotFoundError, LookupError, ValueError, OSError):
            pass
    except ImportError:
        pass
    if pkg == PACKAGE:
        path = os.path.join(os.path.dirname(sys.executable), exe)
        if os.access(path, os.X_OK):
            return path
        found = shutil.which(exe)
        if found:
            return found
    raise LaunchError(f"executable {exe!r} of package {pkg!r} not found (build it with colcon, or make setup)")


def default_launch_file() -> str:
    return os.path.join(find_package_share(PACKAGE), "launch", LAUNCH_FILE)


# ---------------------------------------------------------------- substitutions

_SUB = re.compile(r"\$\(")


def _split_sub(text: str, start: int, where: str) -> int:
    """Index just past the ')' closing the substitution that opens at text[start:start + 2]."""
    depth, i = 0, start
    while i < len(text):
        if text.startswith("$(", i):
            depth += 1
            i += 2
            continue
        if text[i] == ")":
            depth -= 1
            if depth == 0:
                return i + 1
        i += 1
    raise LaunchError(f"{where}: unclosed substitution in {text!r}")


def substitute(text: str, config: dict, where: str) -> str:
    """Expand $(var x) and $(find-pkg-share pkg) (nested ones too); any other $(...) is an error."""
    out, i = [], 0
    while True:
        m = _SUB.search(text, i)
        if not m:
            out.append(text[i:])
            return "".join(out)
        out.append(text[i:m.start()])
        end = _split_sub(text, m.start(), where)
        inner = substitute(text[m.start() + 2:end - 1], config, where).strip()
        kind, _, arg = inner.partition(" ")
        arg = arg.strip()
        if not arg or " " in arg:
            raise LaunchError(f"{where}: $({inner}) takes exactly one argument")
        if kind == "var":
            if arg not in config:
                raise LaunchError(f"{where}: launch configuration {arg!r} is not set")
            out.append(config[arg])
        elif kind == "find-pkg-share":
            out.append(find_package_share(arg))
        else:
            raise LaunchError(f"{where}: substitution $({kind} ...) is not supported (only var, find-pkg-share)")
        i = end


def condition(text: str, where: str) -> bool:
    """launch's rule: 'true'/'1' and 'false'/'0', any case, nothing else."""
    value = text.strip().lower()
    if value in ("true", "1"):
        return True
    if value in ("false", "0"):
        return False
    raise LaunchError(f"{where}: condition {text!r} is neither true/1 nor false/0")


def _typed(text: str, where: str):
    """A parameter value as launch_ros types it (YAML); scalars only."""
    try:
        value = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise LaunchError(f"{where}: value {text!r} is not valid YAML ({exc.__class__.__name__})") from None
    if value is None or not isinstance(value, (bool, int, float, str)):
        raise LaunchError(f"{where}: value {text!r} must be a bool, number or string")
    return value


_PLAIN = re.compile(r"[A-Za-z_/][A-Za-z0-9_./-]*")
_YAML_WORDS = {"y", "n", "yes", "no", "on", "off", "true", "false", "null", "nan", "inf"}


def _ros_arg_value(value) -> str:
    """A typed value as rcl reads it back from `-p name:=value` (YAML)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float)):
        return repr(value)
    # a string stays plain only where no YAML reader (1.1 or 1.2) could take it for anything else
    plain = _PLAIN.fullmatch(value) and value.lower() not in _YAML_WORDS
    return value if plain else "'" + value.replace("'", "''") + "'"


def _namespace_ok(ns: str, where: str) -> str:
    from rclpy.exceptions import InvalidNamespaceException
    from rclpy.validate_namespace import validate_namespace
    try:
        validate_namespace(ns)
    except InvalidNamespaceException as exc:
        raise LaunchError(f"{where}: invalid namespace {ns!r}: {str(exc).splitlines()[0]}") from None
    return ns


def _node_name_ok(name: str, where: str) -> str:
    from rclpy.exceptions import InvalidNodeNameException
    from rclpy.validate_node_name import validate_node_name
    try:
        validate_node_name(name)
    except InvalidNodeNameException as exc:
        raise LaunchError(f"{where}: invalid node name {name!r}: {str(exc).splitlines()[0]}") from None
    return name


# ---------------------------------------------------------------- the reader

class _Reader:
    def __init__(self, path: str, args: dict):
        self.path = path
        self.given = {}
        for key, value in args.items():
            if isinstance(value, bool):
                value = "true" if value else "false"
            if not isinstance(value, str):
                raise LaunchError(f"launch argument {key}:= must be a string, got {type(value).__name__}")
            self.given[str(key)] = value
        self.procs: list[Proc] = []

    def where(self, el) -> str:
        return f"{self.path}: <{el.tag}{' name=' + repr(el.get('name')) if el.get('name') else ''}>"

    def check(self, el, required=()):
        if el.tag not in _ATTRS:
            raise LaunchError(f"{self.path}: tag <{el.tag}> is not supported here "
                              f"(supported: {', '.join(sorted(_ATTRS))})")
        extra = set(el.attrib) - _ATTRS[el.tag]
        if extra:
            raise LaunchError(f"{self.where(el)}: attribute(s) {', '.join(sorted(extra))} not supported "
                              f"(allowed: {', '.join(sorted(_ATTRS[el.tag])) or 'none'})")
        for a in required:
            if el.get(a) is None:
                raise LaunchError(f"{self.where(el)}: attribute {a!r} is required")
        allowed = _CHILDREN.get(el.tag, set())
        for child in el:
            if child.tag not in allowed:
                raise LaunchError(f"{self.where(el)}: child <{child.tag}> is not supported here"
                                  + (f" (allowed: {', '.join(sorted(allowed))})" if allowed else ""))
        for text in [el.text] + [child.tail for child in el]:
            if (text or "").strip():
                raise LaunchError(f"{self.where(el)}: unexpected text {text.strip()!r}")

    def run(self) -> list[Proc]:
        try:
            root = ET.parse(self.path).getroot()
        except FileNotFoundError:
            raise LaunchError(f"launch file {self.path} not found") from None
        except ET.ParseError as exc:
            raise LaunchError(f"{self.path}: not well-formed XML: {exc}") from None
        if root.tag != "launch":
            raise LaunchError(f"{self.path}: the root must be <launch>, not <{root.tag}>")
        for el in root.iter():  # the whole file, also what a condition leaves out (record:=false)
            self.check(el)
        declared = [el.get("name") for el in root.iter("arg")]
        unknown = sorted(set(self.given) - set(declared))
        if unknown:
            raise LaunchError(f"{self.path}: unknown launch argument(s) {', '.join(unknown)} "
                              f"(declared: {', '.join(declared)})")
        config = dict(self.given)  # given arguments are set before anything is read, as in ros2 launch
        self.block(root, config, "")
        names = [p.fqn for p in self.procs]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise LaunchError(f"{self.path}: more than one node named {', '.join(dup)}")
        return self.procs

    def block(self, el, config, ns):
        self.check(el)
        for child in el:
            self.check(child)
            if child.tag == "arg":
                self.arg(child, config)
            elif child.tag == "let":
                self.check(child, ("name", "value"))
                config[child.get("name")] = substitute(child.get("value"), config, self.where(child))
            elif child.tag == "push-ros-namespace":
                self.check(child, ("namespace",))
                ns = self.push(ns, substitute(child.get("namespace"), config, self.where(child)), child)
            elif child.tag == "group":
                if self.enabled(child, config):  # a scoped group: its lets and pushes end with it
                    self.block(child, dict(config), ns)
            elif child.tag == "node":
                if self.enabled(child, config):
                    self.node(child, config, ns)

    def enabled(self, el, config) -> bool:
        where = self.where(el)
        if el.get("if") is not None and el.get("unless") is not None:
            raise LaunchError(f"{where}: if and unless together")
        if el.get("if") is not None:
            return condition(substitute(el.get("if"), config, where), where)
        if el.get("unless") is not None:
            return not condition(substitute(el.get("unless"), config, where), where)
        return True

    def arg(self, el, config):
        self.check(el, ("name",))
        name = el.get("name")
        where = self.where(el)
        choices = []
        for c in el:
            self.check(c, ("value",))
            choices.append(c.get("value"))
        if name not in config:
            if el.get("default") is None:
                raise LaunchError(f"{where}: required launch argument {name}:= was not given")
            config[name] = substitute(el.get("default"), config, where)
        if choices and config[name] not in choices:
            raise LaunchError(f"launch argument {name}:={config[name]!r} is not one of {', '.join(choices)}")

    def push(self, previous: str, pushed: str, el) -> str:
        # launch_ros PushRosNamespace: a relative name nests in the current one; '' leaves it as it is
        ns = pushed if pushed.startswith("/") else previous + "/" + pushed
        ns = ns.rstrip("/")
        if ns:
            _namespace_ok(ns, self.where(el))
        return ns

    def node(self, el, config, base_ns):
        self.check(el, ("pkg", "exec"))
        where = self.where(el)
        sub = {a: substitute(el.get(a), config, where) for a in ("pkg", "exec", "name", "namespace") if el.get(a)}
        pkg, exe = sub["pkg"], sub["exec"]
        name = _node_name_ok(sub["name"], where) if "name" in sub else None
        ns = sub.get("namespace", "")
        if not ns.startswith("/"):  # launch_ros Node: relative to the pushed namespace
            ns = (base_ns + "/" + ns).rstrip("/")
            if ns and not ns.startswith("/"):
                ns = "/" + ns
        if ns:
            _namespace_ok(ns, where)
        path = find_executable(pkg, exe)
        argv = [path, "--ros-args"]
        if name:
            argv += ["-r", f"__node:={name}"]
        files, params = [], {}
        for p in el:
            self.check(p)
            pw = f"{where} <param{' name=' + repr(p.get('name')) if p.get('name') else ''}>"
            if p.get("from") is not None:
                if p.get("name") is not None or p.get("value") is not None:
                    raise LaunchError(f"{pw}: from= and name=/value= are mutually exclusive")
                f = substitute(p.get("from"), config, pw)
                if not os.path.isfile(f):
                    d = os.path.dirname(f)
                    have = sorted(x[:-5] for x in os.listdir(d) if x.endswith(".yaml")) if os.path.isdir(d) else []
                    raise LaunchError(f"{pw}: parameter file {f} does not exist"
                                      + (f" (there: {', '.join(have)})" if have else ""))
                files.append(f)
                argv += ["--params-file", f]
            else:
                if p.get("name") is None or p.get("value") is None:
                    raise LaunchError(f"{pw}: needs from=, or name= and value=")
                key = substitute(p.get("name"), config, pw)
                value = _typed(substitute(p.get("value"), config, pw), pw)
                params[key] = value
                argv += ["-p", f"{key}:={_ros_arg_value(value)}"]
        if ns:
            argv += ["-r", f"__ns:={ns}"]
        self.procs.append(Proc(name=name or exe, namespace=ns, package=pkg, executable=exe, path=path,
                               argv=argv, params_files=files, params=params))


def processes(launch_path: str, args: dict) -> list[Proc]:
    """The node processes launch_path starts with these launch arguments ({'namespace': 'lab1', ...}),
    in the file's order. Raises LaunchError naming the element at fault."""
    return _Reader(os.fspath(launch_path), dict(args or {})).run()


def graph_processes(params_file: str, record: bool, namespace: str = "", start: bool = False,
                    launch_path: str | None = None) -> dict[str, Proc]:
    """{node name: Proc} of the package's launch file run with a run's effective parameter file:
    what a one-process-per-node run starts (start=False: the caller calls ilc/start)."""
    procs = processes(launch_path or default_launch_file(),
                      {"params_file": os.path.abspath(params_file), "record": bool(record),
                       "namespace": namespace, "start": bool(start)})
    return {p.name: p for p in procs}


def main(argv=None) -> int:
    """python -m mems_ilc_ros.launch_file [FILE] [name:=value ...]: print the command lines."""
    argv = list(sys.argv[1:] if argv is None else argv)
    path = argv.pop(0) if argv and ":=" not in argv[0] else None
    args = {}
    for a in argv:
        key, sep, value = a.partition(":=")
        if not sep or not key:
            print(f"error: {a!r} is not name:=value", file=sys.stderr)
            return 2
        args[key] = value
    try:
        for p in processes(path or default_launch_file(), args):
            print(p.command_line())
    except LaunchError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
