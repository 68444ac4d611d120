"""
Child processes of rosmotor: started, watched, signalled and reaped in one place.

Every child starts in a session of its own, so a terminal's Ctrl-C reaches only
the process that started it (the launcher then stops the nodes in order).
Signals go to the child's whole process group, as a terminal sends them:
``ros2 run`` ignores SIGINT and waits for the node it started, which must hear
the signal itself. Whatever a child starts stays in its session, and the
kernel never hands out a PID that a live session still carries, so every
process started here is found again by its session id and ended before its
starter returns, ``ros2 run`` grandchildren included.
"""
import os
import shutil
import signal
import subprocess
import sys
import time

from rosmotor.nodes.env import die_with_parent, DIE_WITH_PARENT_ENV, prctl

PR_SET_CHILD_SUBREAPER = 36
POLL_S = 0.02


def rosmotor_exe():
    """
    The ``rosmotor`` command of this environment (beside this Python), else the one on PATH.
    """
    exe = os.path.join(os.path.dirname(sys.executable), 'rosmotor')
    return exe if os.path.exists(exe) else (shutil.which('rosmotor') or exe)


def become_subreaper():
    """
    Adopt orphaned descendants (PR_SET_CHILD_SUBREAPER), so that they are reaped here.
    """
    return prctl(PR_SET_CHILD_SUBREAPER, 1)


def _child_setup():
    # Runs in the child before exec: it ends with the process that started it.
    die_with_parent()


def _stat(pid):
    """
    ``(state, ppid, session)`` of a process, or None once it has gone.
    """
    try:
        with open('/proc/%d/stat' % pid, 'rb') as f:
            text = f.read().decode('ascii', 'replace')
    except OSError:
        return None
    fields = text.rsplit(')', 1)[-1].split()
    return fields[0], int(fields[1]), int(fields[3])


def session_members(sessions):
    """
    ``{pid: (state, ppid, session)}`` of every process in one of ``sessions``.
    """
    sessions = set(sessions)
    out = {}
    if not sessions:
        return out
    for name in os.listdir('/proc'):
        if not name.isdigit():
            continue
        st = _stat(int(name))
        if st is not None and st[2] in sessions:
            out[int(name)] = st
    return out


def _reap_adopted(members):
    """
    Reap the zombies among ``members`` that this process adopted as a subreaper.
    """
    me = os.getpid()
    for pid, (state, ppid, _) in members.items():
        if state == 'Z' and ppid == me:
            try:
                os.waitpid(pid, os.WNOHANG)
            except ChildProcessError:
                pass


def tail_file(path, lines=8, indent='    '):
    """
    The last ``lines`` lines of a log file, indented (for error messages).
    """
    try:
        with open(path, 'rb') as f:
            f.seek(0, os.SEEK_END)
            f.seek(max(0, f.tell() - 64 * 1024))
            text = f.read().decode('utf-8', 'replace').strip().splitlines()
    except (OSError, TypeError):
        return ''
    return '\n'.join(indent + s for s in text[-lines:])


class Child:
    """
    A started child process and everything it started in turn (its session).

    Parameters
    ----------
    name : str
        What error messages call it (a node name, a run name).
    popen : subprocess.Popen
        The direct child; its PID is the session and process-group id.
    log : str, optional
        The file its output goes to.
    """

    def __init__(self, name, popen, log=None):
        self.name, self.popen, self.log = name, popen, log

    @property
    def pid(self):
        """
        PID of the direct child (also its session and process-group id).
        """
        return self.popen.pid

    @property
    def returncode(self):
        """
        Exit code of the direct child, or None while it runs.
        """
        return self.popen.returncode

    def poll(self):
        """
        Exit code of the direct child, or None while it runs (reaps it once ended).
        """
        return self.popen.poll()

    def members(self):
        """
        ``{pid: (state, ppid, session)}`` of the processes still in its session.
        """
        return session_members((self.pid,))

    def gone(self):
        """
        True once the direct child and every process of its session have ended.
        """
        if self.popen.poll() is None:
            return False
        members = self.members()
        _reap_adopted(members)
        return all(state == 'Z' for state, _, _ in members.values())

    def signal(self, sig):
        """
        Send ``sig`` to the child's whole process group, as a terminal does.
        """
        members = self.members()
        if self.popen.poll() is None or any(st != 'Z' for st, _, _ in members.values()):
            # Only while the group exists: its id is then nobody else's.
            try:
                os.killpg(self.pid, sig)
            except (ProcessLookupError, PermissionError):
                pass
        # A process of the session that left the group still hears it.
        for pid, (state, _, _) in members.items():
            if state != 'Z' and pid != self.pid:
                try:
                    if os.getpgid(pid) != self.pid:
                        os.kill(pid, sig)
                except (ProcessLookupError, PermissionError):
                    pass

    def wait(self, timeout):
        """
        Wait up to ``timeout`` s for the whole session to end; True if it did.
        """
        deadline = time.monotonic() + timeout
        while not self.gone():
            if time.monotonic() >= deadline:
                return False
            time.sleep(POLL_S)
        return True

    def kill(self):
        """
        SIGKILL the whole session and reap what can be reaped.
        """
        self.signal(signal.SIGKILL)
        self.wait(10.0)

    def tail(self, lines=8):
        """
        The last lines the child printed (when its output goes to a log file).
        """
        return tail_file(self.log, lines) if self.log else ''


def start(name, cmd, env, log=None, stdout=None, stderr=None, cwd=None):
    """
    Start ``cmd`` as a :class:`Child` in a session of its own.

    Output goes to the file ``log`` (stdout and stderr together) or to
    ``stdout``/``stderr`` as given to :class:`subprocess.Popen`. The child gets
    SIGTERM if the starter dies, and asks for the same for its own children
    (:func:`die_with_parent_if_asked`).

    Raises
    ------
    OSError
        If the command cannot be started.
    """
    env = dict(env)
    env[DIE_WITH_PARENT_ENV] = '1'
    if log is not None:
        with open(log, 'wb') as f:
            p = subprocess.Popen(cmd, env=env, stdout=f, stderr=subprocess.STDOUT,
                                 stdin=subprocess.DEVNULL, start_new_session=True,
                                 preexec_fn=_child_setup, cwd=cwd)
    else:
        p = subprocess.Popen(cmd, env=env, stdout=stdout, stderr=stderr,
                             stdin=subprocess.DEVNULL, start_new_session=True,
                             preexec_fn=_child_setup, cwd=cwd, text=stdout is not None)
    return Child(name, p, log)


def stop(children, sig=signal.SIGINT, timeout=10.0, on_kill=None):
    """
    Stop ``children`` together: ``sig`` to each group, SIGKILL after ``timeout`` s.

    Parameters
    ----------
    children : iterable of Child
    sig : int
        The first signal (SIGINT: what a terminal's Ctrl-C sends).
    timeout : float
        Seconds to wait for every session to end before killing what is left.
    on_kill : callable, optional
        Called with each child that had to be killed.

    Returns
    -------
    list of Child
        Those that had to be killed.
    """
    children = [c for c in children if not c.gone()]
    for c in children:
        c.signal(sig)
    deadline = time.monotonic() + timeout
    killed = []
    for c in children:
        if not c.wait(max(0.0, deadline - time.monotonic())):
            if on_kill is not None:
                on_kill(c)
            c.kill()
            killed.append(c)
    return killed


def kill_all(children):
    """
    SIGKILL every session at once, then reap.
    """
    children = list(children)
    for c in children:
        c.signal(signal.SIGKILL)
    for c in children:
        c.wait(10.0)


def strays(children):
    """
    PIDs of processes of these children's sessions that are still alive.
    """
    members = session_members(c.pid for c in children)
    _reap_adopted(members)
    return sorted(pid for pid, (state, _, _) in members.items() if state != 'Z')
