"""Parameters: Table 1 defaults, the YAML file, and every validation error's message."""
import math

import pytest
import yaml

from truck_drivetrain.params import ALL_SPECS, PARAM_SPECS, ParameterError, Params, load_params

CONFIG = 'config/truck.yaml'


def test_defaults_are_table_1_and_model_md():
    p = Params()
    assert (p.c_s, p.c1, p.c2, p.c3, p.c_t, p.c_o) == (14300, 500000, 693000, 500000, 3200000, 250000)
    assert (p.c34, p.c56, p.c78, p.c910, p.k34, p.k56, p.k78, p.k910) == (5000,) * 4 + (6000, 6000, 7000, 7000)
    assert (p.I_z, p.I_t, p.I3, p.I4, p.I5, p.I6, p.I7, p.I8, p.I9, p.I10) == (
        3.73, 18.5, 2.5, 4, 4, 2.5, 2.5, 4, 2.5, 2.5)
    assert (p.i1, p.i2, p.i3, p.i4, p.r4, p.r6, p.r8, p.r10, p.r_d) == (4.5, 4.5, 3, 2, .15, .3, .15, .3, .5)
    assert (p.m, p.M_emin, p.M_emax, p.eta_u, p.f, p.g, p.KA, p.alpha) == (18895, 150, 825, .88, .01, 9.81, .75, 0)
    assert (p.k_mesh, p.zeta_mesh, p.v_eps) == (4e8, 0.05, 0.01)
    assert math.isinf(p.c_d) and p.c_sd == p.c_s


def test_c_u_follows_eq_9_and_table_2():
    # Table 2 lists c_u's starting value as 231884.
    assert Params().c_u == pytest.approx(231884.06, abs=0.01)


def test_config_file_is_ros2_params_form_and_matches_defaults():
    doc = yaml.safe_load(open(CONFIG))
    assert list(doc) == ['/**'] and 'ros__parameters' in doc['/**']
    assert set(doc['/**']['ros__parameters']) == {s.name for s in ALL_SPECS}
    assert load_params(CONFIG) == Params()


def test_every_parameter_states_its_unit_in_the_config_file():
    lines = [ln for ln in open(CONFIG) if ln.startswith('    ') and ':' in ln]
    assert len(lines) == len(ALL_SPECS)
    for ln in lines:
        assert '#' in ln and ln.split('#', 1)[1].strip(), ln


@pytest.mark.parametrize('name,kind', [('I_z', 'inertia'), ('c_s', 'stiffness'), ('i2', 'ratio'),
                                       ('r6', 'radius'), ('m', 'mass')])
@pytest.mark.parametrize('value', [0.0, -1.0])
def test_non_positive_physical_values_are_refused_by_name(name, kind, value):
    with pytest.raises(ParameterError, match=rf"'{name}' = {value!r}; an? {kind} must be > 0"):
        Params(**{name: value})


def test_negative_damping_is_refused():
    with pytest.raises(ParameterError, match=r"'k34' = -1.0; must be >= 0"):
        Params(k34=-1.0)


def test_nan_and_non_numbers_are_refused():
    with pytest.raises(ParameterError, match=r"'c1' = nan"):
        Params(c1=float('nan'))
    with pytest.raises(ParameterError, match=r"'c1' = 'stiff' is not a number"):
        Params.from_mapping({'c1': 'stiff'})
    with pytest.raises(ParameterError, match=r"'I3' = True is not a number"):
        Params.from_mapping({'I3': True})


def test_only_c_d_may_be_infinite():
    assert Params(c_d=float('inf')).c_sd == 14300
    assert Params(c_d=1e5).c_sd == pytest.approx(14300 * 1e5 / (14300 + 1e5))
    with pytest.raises(ParameterError, match=r"'c_s' = inf; expected a finite number"):
        Params(c_s=float('inf'))


def test_unknown_key_lists_the_known_ones(tmp_path):
    with pytest.raises(ParameterError, match=r"unknown parameter 'cs'; known parameters: c_s, c_d"):
        Params.from_mapping({'cs': 1.0})


def test_missing_key_in_a_file_is_named(tmp_path):
    doc = yaml.safe_load(open(CONFIG))
    del doc['/**']['ros__parameters']['k78']
    path = tmp_path / 'partial.yaml'
    path.write_text(yaml.safe_dump(doc))
    with pytest.raises(ParameterError, match=r'missing parameter\(s\) k78'):
        load_params(path)


def test_malformed_yaml_says_where(tmp_path):
    path = tmp_path / 'bad.yaml'
    path.write_text('/**:\n  ros__parameters:\n    c_s: [1, 2\n')
    with pytest.raises(ParameterError, match=r'bad.yaml: not valid YAML at line \d+, column \d+'):
        load_params(path)


def test_missing_file_is_named(tmp_path):
    with pytest.raises(ParameterError, match='nope.yaml not found'):
        load_params(tmp_path / 'nope.yaml')


def test_a_bad_value_in_a_file_names_file_key_and_value(tmp_path):
    doc = yaml.safe_load(open(CONFIG))
    doc['/**']['ros__parameters']['I5'] = -4.0
    path = tmp_path / 'neg.yaml'
    path.write_text(yaml.safe_dump(doc))
    with pytest.raises(ParameterError, match=r"neg.yaml: parameter 'I5' = -4.0; an? inertia must be > 0"):
        load_params(path)


def test_run_keys_in_a_params_file_are_not_truck_parameters(tmp_path):
    doc = yaml.safe_load(open(CONFIG))
    doc['/**']['ros__parameters'].update({'model': 'series', 'step': 0.001})
    path = tmp_path / 'with_run_keys.yaml'
    path.write_text(yaml.safe_dump(doc))
    assert load_params(path) == Params()


def test_replace_validates():
    assert Params().replace(c_s=20000.0).c_s == 20000.0
    with pytest.raises(ParameterError, match="unknown parameter 'c99'"):
        Params().replace(c99=1.0)
    with pytest.raises(ParameterError, match="'m' = -5.0"):
        Params().replace(m=-5.0)


def test_M_emin_above_M_emax_is_refused():
    with pytest.raises(ParameterError, match='M_emin = 900 is above M_emax = 825'):
        Params(M_emin=900.0)


def test_every_parameter_of_the_simulator_node_is_a_spec_or_a_run_key():
    # a node's params file loads offline too (simulate --config): the node's own keys are ignored there
    from truck_drivetrain.nodes.simulator import RUN_PARAMETERS, START_PARAMETERS
    from truck_drivetrain.params import RUN_KEYS, node_parameters
    assert set(RUN_PARAMETERS) | set(START_PARAMETERS) <= RUN_KEYS
    assert set(node_parameters()) == {s.name for s in ALL_SPECS} and not RUN_KEYS & set(node_parameters())


def test_the_schema_is_generated_from_the_spec_table():
    from truck_drivetrain.params import (KINDS, check_relations, coerce, node_parameter, runner_parameters,
                                         runner_specs)
    import dataclasses
    # Params: one field per spec, the table's default and its kind's type
    fields = {f.name: f for f in dataclasses.fields(Params)}
    assert list(fields) == [s.name for s in ALL_SPECS]
    for s in ALL_SPECS:
        assert fields[s.name].default == s.default and getattr(Params(), s.name) == s.default
        assert s.kind in KINDS
    # the node's declaration: type, unit, read-only, the truck's closed range
    d = node_parameter(next(s for s in ALL_SPECS if s.name == 'eta_u'))
    assert (d.type, d.range, d.read_only, d.description) == ('double', (0.0, 1.0), True,
                                                             'overall transmission efficiency [-]')
    assert node_parameter(next(s for s in ALL_SPECS if s.name == 'engine_speed_rpm')).dynamic_typing
    # coercion: an integer for a double, integers for a double list, an empty list that rcl reads as bytes
    assert coerce('double', 'integer', 20000) == ('double', 20000.0)
    assert coerce('double_array', 'integer_array', [1, 2]) == ('double_array', [1.0, 2.0])
    assert coerce('double_array', 'byte_array', b'') == ('double_array', [])
    assert coerce('integer', 'integer', 3) is None and coerce('double', 'string', 'x') is None
    # the runners' lists: the truck's to every one, c_u to the sensitivity and the sweep, the plant's by name
    truck = [s.name for s in PARAM_SPECS]
    assert runner_parameters('sensitivity') == tuple(truck) + ('c_u', 'backlash', 'engine_lag')
    assert runner_parameters('sweep')[:len(truck) + 1] == tuple(truck) + ('c_u',)
    assert 'wheel_speed_teeth' in runner_parameters('sweep') and 'engine_delay' not in runner_parameters('sweep')
    assert [s.name for s in runner_specs('fmu')][len(truck):len(truck) + 4] == [
        'backlash', 'engine_lag', 'engine_delay', 'clutch_torque_nm']
    with pytest.raises(ParameterError, match="runner 'bogus'"):
        runner_specs('bogus')
    # the cross-check, on one set and on a sweep's columns
    import numpy as np
    with pytest.raises(ParameterError, match='^variant 2: M_emin = 900 is above M_emax = 825'):
        check_relations({**Params().as_dict(), 'M_emin': np.array([100.0, 200.0, 900.0])})
