import click

@click.group()
def cli():
    """poserefine"""
