fn main() {
    eprintln!("gpcr: command line being built");
}
