"""Prompt templates: packaged files load, variables are checked both ways, ref names the version."""

import string

import pytest

from a4d_edge.discovery.prompts import (
    TemplateError,
    available_templates,
    load_template,
    load_template_file,
    parse_template,
    render,
    template_variables,
)
from a4d_edge.errors import ConfigError

SMALL = '''
name = "tiny"
version = 3
variables = ["who", "what"]
system = "You are $who. Costs $$5. JSON like {\\"a\\": 1} is plain text."
user = "Say ${what}."
[defaults]
what = "hello"
[notes]
x = "kept"
'''


def test_packaged_templates_load_with_their_versioned_ref():
    assert {"propose", "label"} <= set(available_templates())
    propose, label = load_template("propose"), load_template("label")
    assert propose.ref == "propose@1" and label.ref == "label@1"
    assert set(propose.variables) == {"task", "required", "known_extras"} and "task" in propose.defaults
    assert set(label.variables) == {"affordance", "antonym", "definition"} and "definition" in label.defaults
    assert "graspable" in label.tables["definitions"] and "traversable" in label.tables["definitions"]
    for t in (propose, label):
        assert "JSON" in t.system  # OpenAI's JSON mode refuses a request whose messages never say JSON
        assert template_variables(t.system) | template_variables(t.user) == set(t.variables)


def test_render_fills_variables_like_string_template():
    t = parse_template(SMALL)
    r = render(t, who="a robot helper", what="hi")
    assert r.ref == "tiny@3"
    assert r.system == string.Template(t.system).substitute(who="a robot helper")
    assert r.system.endswith('Costs $5. JSON like {"a": 1} is plain text.')
    assert r.user == "Say hi."
    assert t.tables == {"notes": {"x": "kept"}}


def test_render_refuses_a_missing_or_unknown_variable():
    t = parse_template(SMALL)
    with pytest.raises(TemplateError, match=r"missing \['what'\]"):
        render(t, who="x")
    with pytest.raises(TemplateError, match=r"unknown \['colour'\]"):
        render(t, who="x", what="y", colour="red")
    with pytest.raises(TemplateError, match="no default"):
        render(t, who=None, what="y")
    with pytest.raises(TemplateError, match="string or a list"):
        render(t, who=3, what="y")
    assert issubclass(TemplateError, ConfigError)


def test_none_takes_the_default_and_lists_are_joined():
    t = parse_template(SMALL)
    assert render(t, who=["arm", "quadruped"], what=None).system.startswith("You are arm, quadruped.")
    assert render(t, who=[], what=None).user == "Say hello."
    assert render(t, who=[], what="x").system.startswith("You are none.")


@pytest.mark.parametrize("broken, match", [
    (SMALL.replace('variables = ["who", "what"]', 'variables = ["who"]'), "do not match"),
    (SMALL.replace('variables = ["who", "what"]', 'variables = ["who", "what", "extra"]'), "do not match"),
    (SMALL.replace("Costs $$5", "Costs $5"), "starts no variable"),
    (SMALL.replace("version = 3", 'version = "3"'), "version"),
    (SMALL.replace('name = "tiny"', 'name = "Tiny Prompt"'), "name"),
    (SMALL.replace('what = "hello"', 'where = "here"'), "unknown variables"),
    (SMALL.replace('user = "Say ${what}."\n', ""), "missing key 'user'"),
    ('stray = 1\n' + SMALL, "unknown key"),
])
def test_inconsistent_template_files_are_refused(broken, match):
    with pytest.raises(TemplateError, match=match):
        parse_template(broken)


def test_templates_load_from_a_file_and_unknown_names_are_refused(tmp_path):
    path = tmp_path / "tiny.toml"
    path.write_text(SMALL)
    assert load_template_file(path).ref == "tiny@3"
    assert load_template(str(path)).ref == "tiny@3"
    with pytest.raises(TemplateError, match="no packaged prompt template"):
        load_template("nonexistent")
    with pytest.raises(TemplateError, match="does not exist"):
        load_template_file(tmp_path / "absent.toml")
