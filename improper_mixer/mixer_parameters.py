"""The mixer node's parameters: declared from :data:`improper_mixer.config.MIXER_PARAMETERS` with
their descriptions, ranges and read-only flags, and changed at run time (``ros2 param set``)
through the same check as at start-up (:meth:`MixerConfig.from_params`) and
:meth:`improper_mixer.mixer.Mixer.reconfigure`. A mixin of :class:`~improper_mixer.mixer_node.MixerNode`.
"""
from __future__ import annotations

import array
import copy
import math

from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, SetParametersResult
from rclpy.exceptions import InvalidParameterTypeException, ParameterUninitializedException
from rclpy.parameter import Parameter

from .config import DYNAMIC_PARAMETERS, INPUT_DEFAULTS, MIXER_PARAMETERS, MixerConfig

__all__ = ['MixerParameters', 'declare_specs', 'declare_value', 'ARRAY_TYPES']


#: Parameters declared by type, with no default value: (type, what a value must be).
ARRAY_TYPES = {'controllers': (Parameter.Type.STRING_ARRAY, 'a list of controller names (strings)'),
               'theta': (Parameter.Type.DOUBLE_ARRAY, 'a list of numbers')}


def declare_value(node, key, default, descriptor):
    """Declare one parameter on ``node``. A double also takes an integer (``timeout: 1``), as the
    sim nodes do; anything else of the wrong type is refused naming the parameter."""
    if isinstance(default, float):
        descriptor.dynamic_typing = True
        value = node.declare_parameter(key, default, descriptor).value
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ValueError(f'parameter {key!r} must be a number, got {value!r}')
        return float(value)
    try:
        return node.declare_parameter(key, default, descriptor).value
    except InvalidParameterTypeException as exc:
        raise ValueError(f'parameter {key!r} has the wrong type: {exc}') from None


def declare_specs(node, specs, read_only: bool = False) -> dict:
    """Declare every :class:`~improper_mixer.config.ParameterSpec` of ``specs`` on ``node`` with its
    description (the array ones by type: unset, they are ``[]`` / None); returns name -> value."""
    values = {}
    for spec in specs:
        descriptor = ParameterDescriptor(description=spec.description, read_only=read_only)
        if spec.name in ARRAY_TYPES:  # no default value: declared by type
            kind, what = ARRAY_TYPES[spec.name]
            try:
                node.declare_parameter(spec.name, kind, descriptor)
                values[spec.name] = list(node.get_parameter(spec.name).value or [])
            except ParameterUninitializedException:
                values[spec.name] = [] if spec.name == 'controllers' else None
            except InvalidParameterTypeException as exc:
                raise ValueError(f'parameter {spec.name!r} must be {what}: {exc}') from None
            continue
        values[spec.name] = declare_value(node, spec.name, spec.default, descriptor)
    return values


class MixerParameters:
    """Declares, describes and changes the mixer's parameters (needs ``self.mixer`` and ``self.cfg``
    once configured)."""

    def _declare_parameters(self) -> dict:
        self._specs = {spec.name: spec for spec in MIXER_PARAMETERS}
        values = declare_specs(self, MIXER_PARAMETERS)
        for n in dict.fromkeys(values['controllers']):  # MixerConfig names a duplicate or empty entry
            if n:
                values[f'inputs.{n}.topic'] = declare_value(
                    self, f'inputs.{n}.topic', f'{n}/command', ParameterDescriptor(description=f"topic of {n}'s commands"))
                values[f'inputs.{n}.timeout'] = declare_value(
                    self, f'inputs.{n}.timeout', INPUT_DEFAULTS['timeout'],
                    ParameterDescriptor(description=f's within which {n} must answer a tick, else it is masked '
                                                    '(> 0); applies at once'))
        return values

    def _describe_parameters(self) -> None:
        """Ranges and read-only flags on the declared parameters (after the start-up check, so
        that a bad value is reported by MixerConfig's message, not by rclpy's range check)."""
        for name, value in self._values.items():
            if value is None:  # declared by type and unset (theta): _on_set_parameters refuses it
                continue
            spec = self._specs.get(name)
            descriptor = copy.deepcopy(self.describe_parameter(name))  # rclpy hands out its own copy
            dynamic = self._dynamic(name)
            descriptor.read_only = not dynamic
            bounds = spec.range if spec is not None else (0.0, math.inf) if name.endswith('.timeout') else None
            if bounds is not None and isinstance(bounds[0], float):
                descriptor.floating_point_range = [FloatingPointRange(from_value=bounds[0], to_value=bounds[1])]
            elif bounds is not None:
                descriptor.integer_range = [IntegerRange(from_value=bounds[0], to_value=bounds[1], step=1)]
            self.set_descriptor(name, descriptor)

    @staticmethod
    def _dynamic(name: str) -> bool:
        return name in DYNAMIC_PARAMETERS or (name.startswith('inputs.') and name.endswith('.timeout'))

    def _on_set_parameters(self, params) -> SetParametersResult:
        """``ros2 param set``: a dynamic parameter is checked as at start-up (MixerConfig) and
        applied (Mixer.reconfigure); rclpy refuses the read-only ones before this is called."""
        changed = {p.name: (list(p.value) if isinstance(p.value, (tuple, array.array)) else p.value) for p in params}
        fixed = [name for name in changed if not self._dynamic(name)]
        if fixed:
            return SetParametersResult(successful=False, reason=f'read-only while the node runs: {fixed}')
        merged = {**self._values, **changed}
        try:
            cfg = MixerConfig.from_params(merged)
        except ValueError as exc:
            return SetParametersResult(successful=False, reason=str(exc))
        if cfg.learner.learning_rate != self.cfg.learner.learning_rate and \
                not hasattr(self.mixer.learner, 'learning_rate'):
            return SetParametersResult(successful=False, reason='this learner has no learning_rate')
        self._values, self.cfg = merged, cfg
        self.mixer.reconfigure(cfg)
        self.get_logger().info('applied ' + ', '.join(f'{k}={v!r}' for k, v in changed.items()))
        return SetParametersResult(successful=True)
