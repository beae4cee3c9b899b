"""The ``navlearn`` command line: parse the options, build a config, call one library
function, print.

``app`` holds the group (``navlearn.cli.app:main``, the console script), how every command
ends and the option types; ``options`` the options several commands share; ``progress``
the progress bars. The commands live in modules by job, each imported only when one of
its commands runs: ``simulate`` (train, run, demo), ``recordings`` (inspect, rebuild,
states, repack, export), ``view`` (view, plot), ``adapt`` (relearn, adapt, table),
``experiments`` (experiment ...) and ``worlds``. They may import the library; the library
never imports them.
"""
