"""What to do with a finished (or killed) run: read its folder, plot it, list runs.

`runfolder` reads a run folder into a typed record, `plots` draws it with
matplotlib, `html` puts the plots and tables on one self-contained page, and
`cli` holds the `minions report` and `minions runs` commands. Nothing here
imports torch or a backend: a report is quick to make on any machine that
has the run folder.
"""
