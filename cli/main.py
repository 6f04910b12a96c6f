import typer
app = typer.Typer(no_args_is_help=True)
@app.command()
def version():
    import stubborn
    print(stubborn.__version__)
